#!/usr/bin/env bash
# A Docker engine, a stand-in base image and glucorl's image on a Debian machine that has
# Debian's package mirror and PyPI but no image registry (the project's dev machine).
# Idempotent: each step is skipped when its result is there; it says what it did.
#
#   docker/dev-engine.sh          # all of it: engine, base, image
#   docker/dev-engine.sh engine   # docker.io and docker-compose (apt) if missing, dockerd
#   docker/dev-engine.sh base     # the base image (apt's debootstrap: bookworm + python3, gcc)
#   docker/dev-engine.sh image    # glucorl's image (docker build, with the cache)
#   docker/dev-engine.sh env      # export lines: the build arguments for docker-compose
#   GLUCORL_IMAGE=glucorl:test docker/dev-engine.sh image     # another tag
#
# Needs root (apt-get, dockerd, debootstrap). Settings (environment):
#   GLUCORL_BASE   base image name          (default glucorl-base:bookworm)
#   GLUCORL_IMAGE  the project's image name (default glucorl:latest)
#   DOCKERD_LOG    dockerd's log            (default /var/log/dockerd.log)
#   GLUCORL_BUILD_FLAGS  more docker build flags, e.g. --no-cache (a cold build)
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
BASE=${GLUCORL_BASE:-glucorl-base:bookworm}
IMAGE=${GLUCORL_IMAGE:-glucorl:latest}
TORCH_VERSION=$(grep -o 'torch==[0-9.]*' "$ROOT/Makefile" | head -1 | cut -d= -f3)
LOCAL="$ROOT/docker/local"
log() { printf 'dev-engine: %s\n' "$*"; }

apt_install() {
    log "installing $* (apt)"
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "$@" \
        > /tmp/dev-engine-apt.log 2>&1 \
        || { apt-get update -q > /dev/null && DEBIAN_FRONTEND=noninteractive \
             apt-get install -y -q --no-install-recommends "$@" > /tmp/dev-engine-apt.log 2>&1; } \
        || { tail -20 /tmp/dev-engine-apt.log >&2; exit 1; }
}

# An engine that answers `docker info`: Debian's docker.io and dockerd in the background
# (nothing is installed or started when one answers already).
engine() {
    if docker info > /dev/null 2>&1; then
        log "dockerd answers ($(docker version -f '{{.Server.Version}}'))"
        return
    fi
    command -v dockerd > /dev/null || apt_install docker.io
    local logf=${DOCKERD_LOG:-/var/log/dockerd.log}
    log "starting dockerd in the background (log: $logf)"
    nohup setsid dockerd > "$logf" 2>&1 < /dev/null &
    for _ in $(seq 60); do
        docker info > /dev/null 2>&1 && { log "dockerd answers ($(docker version -f '{{.Server.Version}}'))"; return; }
        sleep 1
    done
    log "dockerd did not answer within 60 s; see $logf"; tail -5 "$logf" >&2; exit 1
}

# A compose tool: `docker compose` (v2) if the CLI has it, else Debian's docker-compose (v1).
compose_tool() {
    if docker compose version > /dev/null 2>&1; then
        log "compose: docker compose ($(docker compose version --short))"
    elif command -v docker-compose > /dev/null; then
        log "compose: $(docker-compose version --short 2>/dev/null | sed 's/^/docker-compose /')"
    else
        apt_install docker-compose
        log "compose: docker-compose $(docker-compose version --short)"
    fi
}

# The stand-in base image: a debootstrap of Debian bookworm with python3 (3.11), its venv and
# pip, gcc and the CA certificates, imported under $BASE.
base() {
    if docker image inspect "$BASE" > /dev/null 2>&1; then
        log "base image $BASE there"
        return
    fi
    command -v debootstrap > /dev/null || apt_install debootstrap
    local dir
    dir=$(mktemp -d /tmp/glucorl-rootfs.XXXXXX)
    log "debootstrap bookworm into $dir (about 2 minutes)"
    debootstrap --variant=minbase \
        --include=python3,python3-venv,python3-pip,gcc,libc6-dev,ca-certificates \
        bookworm "$dir" http://deb.debian.org/debian > /tmp/dev-engine-debootstrap.log 2>&1 \
        || { tail -20 /tmp/dev-engine-debootstrap.log >&2; exit 1; }
    rm -rf "$dir"/var/cache/apt/archives/*.deb "$dir"/var/lib/apt/lists/* \
           "$dir"/usr/share/doc/* "$dir"/usr/share/man/* "$dir"/usr/share/locale/*
    tar -C "$dir" -c . | docker import -c 'CMD ["python3"]' \
        -m "debootstrap bookworm minbase + python3, venv, pip, gcc" - "$BASE" > /dev/null
    rm -rf "$dir"
    log "imported $BASE ($(docker image inspect -f '{{.Size}}' "$BASE" | awk '{printf "%.0f MB", $1/1e6}'))"
}

# The torch CPU wheel for the image's Python (3.11) from pip's find-links folders, and the
# host's CA certificates, into docker/local/ (a hard link where it can: no copy on disk).
stage_local() {
    mkdir -p "$LOCAL"
    local name="torch-${TORCH_VERSION}+cpu-cp311-cp311-manylinux_2_28_x86_64.whl" dir found=
    if [[ -f $LOCAL/$name ]]; then
        log "docker/local/$name there"
    else
        for dir in ${PIP_FIND_LINKS:-} $(pip3 config get global.find-links 2>/dev/null || true) /opt/wheels; do
            [[ -f $dir/$name ]] && { found=$dir/$name; break; }
        done
        if [[ -z $found ]]; then
            log "no $name on this machine: the build takes torch from PyTorch's CPU index"
            return
        fi
        ln -f "$found" "$LOCAL/$name" 2> /dev/null || cp "$found" "$LOCAL/$name"
        log "docker/local/$name from $found"
    fi
    if [[ -f /etc/ssl/certs/ca-certificates.crt ]] \
        && ! cmp -s /etc/ssl/certs/ca-certificates.crt "$LOCAL/host-ca.crt"; then
        cp /etc/ssl/certs/ca-certificates.crt "$LOCAL/host-ca.crt"
        log "docker/local/host-ca.crt: the host's CA certificates"
    fi
}

# The build arguments for this machine, as GLUCORL_* variables (docker-compose.yml reads them).
build_env() {
    echo "GLUCORL_BASE=$BASE"
    ls "$LOCAL"/torch-*.whl > /dev/null 2>&1 && echo "GLUCORL_TORCH_FIND_LINKS=/tmp/local"
    [[ -f $LOCAL/host-ca.crt ]] && echo "GLUCORL_EXTRA_CA_CERTS=host-ca.crt"
    return 0
}

image() {
    stage_local
    local args=() line
    while read -r line; do
        case $line in
            GLUCORL_BASE=*) args+=(--build-arg "BASE=${line#*=}") ;;
            GLUCORL_TORCH_FIND_LINKS=*) args+=(--build-arg "TORCH_FIND_LINKS=${line#*=}") ;;
            GLUCORL_EXTRA_CA_CERTS=*) args+=(--build-arg "EXTRA_CA_CERTS=${line#*=}") ;;
        esac
    done < <(build_env)
    log "docker build -f docker/Dockerfile ${GLUCORL_BUILD_FLAGS:-}${GLUCORL_BUILD_FLAGS:+ }${args[*]} -t $IMAGE ."
    local t0=$SECONDS
    # the classic builder: the CLI here (28.x) has no buildx plugin, and docker-compose 1.29
    # builds that way too (Debian's CLI, /usr/bin/docker, does BuildKit with DOCKER_BUILDKIT=1)
    local logf=/tmp/dev-engine-build.log
    (cd "$ROOT" && DOCKER_BUILDKIT=${DOCKER_BUILDKIT:-0} docker build -f docker/Dockerfile \
        ${GLUCORL_BUILD_FLAGS:-} "${args[@]}" -t "$IMAGE" .) > "$logf" 2>&1 || { tail -30 "$logf" >&2; exit 1; }
    grep -m1 'Sending build context' "$logf" | sed 's/^/dev-engine: /' || true
    log "built $IMAGE in $((SECONDS - t0)) s ($(docker image inspect -f '{{.Size}}' "$IMAGE" | awk '{printf "%.0f MB", $1/1e6}'))"
}

case ${1:-all} in
    engine) engine; compose_tool ;;
    base) engine; base ;;
    image) engine; base; image ;;
    env) stage_local > /dev/null; build_env | sed 's/^/export /' ;;
    all) engine; compose_tool; base; image ;;
    *) echo "usage: $0 [engine|base|image|env|all]" >&2; exit 2 ;;
esac
