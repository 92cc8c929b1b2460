#!/bin/sh
# The entry point of every service of docker/docker-compose.yml (mounted read-only, not in the
# image): Ray's token authentication for the compose cluster, then the service's command.
#
#   ray-auth.sh --create CMD...   the head: a random token in $RAY_AUTH_TOKEN_PATH (a named
#                                 volume) if there is none, owned by $GLUCORL_TOKEN_OWNER
#                                 (the launcher's uid:gid) and 0600 (the head and the workers
#                                 run as root and read it anyway), then CMD
#   ray-auth.sh CMD...            a worker, the launcher: checks the token is readable where
#                                 token auth is on (RAY_AUTH_MODE=token), then CMD
#
# Ray reads the token from the file itself (RAY_AUTH_TOKEN_PATH): it is in no environment
# variable, no image layer and no compose file. A new one: `down --volumes` (the volume goes).
set -eu
token=${RAY_AUTH_TOKEN_PATH:?RAY_AUTH_TOKEN_PATH is not set: ray-auth.sh needs the token file path}

if [ "${1:-}" = "--create" ]; then
    shift
    if [ ! -s "$token" ]; then
        mkdir -p "$(dirname "$token")"
        tmp="$token.new.$$"
        (umask 077 && od -An -N32 -tx1 /dev/urandom | tr -d ' \n' > "$tmp")
        [ "$(wc -c < "$tmp")" -eq 64 ] || { echo "ray-auth: could not generate a token" >&2; exit 1; }
        mv -f "$tmp" "$token"
        echo "ray-auth: generated a new Ray token in $token (the dashboard asks for it: \`exec ray-head cat $token\`)" >&2
    fi
    if [ -n "${GLUCORL_TOKEN_OWNER:-}" ] && [ "$(id -u)" = 0 ]; then
        chown "$GLUCORL_TOKEN_OWNER" "$token"   # every start: the launcher's uid of this `up`
    fi
    chmod 600 "$token"
fi

if [ "${RAY_AUTH_MODE:-}" = "token" ] && [ ! -r "$token" ]; then
    if [ -e "$token" ]; then
        echo "ray-auth: token auth is on but $token is not readable by uid $(id -u) (it is" \
             "$(stat -c %u:%g "$token")'s): start ray-head again with the same" \
             "GLUCORL_UID/GLUCORL_GID, or RAY_AUTH_MODE=disabled for an open cluster" >&2
    else
        echo "ray-auth: token auth is on but there is no token at $token: ray-head creates it" \
             "when it starts (start it first), or RAY_AUTH_MODE=disabled for an open cluster" >&2
    fi
    exit 1
fi
[ "$#" -gt 0 ] || { echo "ray-auth: no command to run" >&2; exit 2; }
exec "$@"
