# A local Ray cluster (head + scalable workers) and a launcher that trains against it.
# Runs with `docker compose` (v2) and with `docker-compose` 1.29 (v1, Debian's). From the
# repository root, with the results in ./runs/compose, owned by you:
#
#   mkdir -p runs && export GLUCORL_UID=$(id -u) GLUCORL_GID=$(id -g)
#   docker compose -f docker/docker-compose.yml -p glucorl up --build --scale ray-worker=3
#   dashboard: http://127.0.0.1:8265 (GLUCORL_DASHBOARD_PORT=8266 for another host port; it
#              asks for the cluster's token: see below)
#   resume:    docker compose -f docker/docker-compose.yml -p glucorl run --rm launcher \
#                python launch.py train --address ray://ray-head:10001 --resume /runs/compose
#
# The launcher is a Ray Client driver (ray://, port 10001): it is no Ray node itself (a driver
# that joins by the GCS address, ray-head:6379, must run on one), so the cluster's nodes are
# the head and the workers; it writes every result file itself, under /runs.
#
# Settings (environment, or a .env file beside this one): GLUCORL_UID/GLUCORL_GID the
# launcher's user (default 1000:1000), GLUCORL_RUNS the host folder mounted at /runs
# (default ../runs, relative to this file), GLUCORL_DASHBOARD_PORT, HEAD_CPUS, WORKER_CPUS,
# WORKERS, OBJECT_STORE_BYTES, GLUCORL_IMAGE (default glucorl:latest), RAY_AUTH_MODE (default
# token); GLUCORL_BASE, GLUCORL_TORCH_FIND_LINKS, GLUCORL_EXTRA_CA_CERTS the image's build
# arguments (docker/Dockerfile; `docker/dev-engine.sh env` prints them for a machine without
# registries).
#
# Token authentication is on by default: the head's first start writes a random token
# (docker/ray-auth.sh, every service's entry point) into the named volume ray-auth, 0600 and
# owned by the launcher's user; every node and the launcher read it there (RAY_AUTH_MODE=token,
# RAY_AUTH_TOKEN_PATH), the GCS, the Ray Client server (10001) and the dashboard ask for it.
# The token is in no image, no compose file and no environment variable; it lasts as long as
# the volume (`down --volumes` drops it, the next `up` makes another one).
#   the token (for the dashboard): docker compose -f docker/docker-compose.yml -p glucorl \
#                                    exec ray-head cat /ray-auth/token
#   an open cluster, on purpose:   RAY_AUTH_MODE=disabled docker compose ... up (every command)
# No port is published but the dashboard's, on the host's loopback.

x-glucorl: &glucorl
  build:
    context: ..
    dockerfile: docker/Dockerfile
    args:
      BASE: ${GLUCORL_BASE:-python:3.11-slim}
      TORCH_FIND_LINKS: ${GLUCORL_TORCH_FIND_LINKS:-}
      EXTRA_CA_CERTS: ${GLUCORL_EXTRA_CA_CERTS:-}
  image: ${GLUCORL_IMAGE:-glucorl:latest}
  shm_size: "2gb"            # Ray's object store lives in /dev/shm (1 GB of it by default)
  entrypoint: ["sh", "/opt/glucorl/ray-auth.sh"]   # the token is there (or no token auth), then the command
  environment:
    RAY_AUTH_MODE: ${RAY_AUTH_MODE:-token}
    RAY_AUTH_TOKEN_PATH: /ray-auth/token
    GLUCORL_TOKEN_OWNER: "${GLUCORL_UID:-1000}:${GLUCORL_GID:-1000}"   # the launcher reads it
    RAY_USAGE_STATS_ENABLED: "0"
    RL_LOGGING_LEVEL: WARNING
  volumes:
    - ./ray-auth.sh:/opt/glucorl/ray-auth.sh:ro
    - ray-auth:/ray-auth:ro

services:
  ray-head:
    <<: *glucorl
    entrypoint: ["sh", "/opt/glucorl/ray-auth.sh", "--create"]   # the token, if there is none
    volumes:
      - ./ray-auth.sh:/opt/glucorl/ray-auth.sh:ro
      - ray-auth:/ray-auth                    # the one service that writes the token
    command: >-
      ray start --head --port=6379 --dashboard-host=0.0.0.0 --dashboard-port=8265
      --num-cpus=${HEAD_CPUS:-1} --object-store-memory=${OBJECT_STORE_BYTES:-1000000000} --block
    ports:
      - "127.0.0.1:${GLUCORL_DASHBOARD_PORT:-8265}:8265"
    healthcheck:             # the GCS and the Ray Client server accept connections (cheap:
      test: ["CMD", "python", "-c",   # `ray status` would take a core-second every time)
             "import socket; [socket.create_connection(('127.0.0.1', p), 2).close() for p in (6379, 10001)]"]
      interval: 5s
      timeout: 10s
      retries: 24

  ray-worker:
    <<: *glucorl
    # a worker's raylet ends 60 s after its head went away; restarted, it waits for and joins
    # the next head (`kill ray-head` + `up -d ray-head`), and the launcher resumes the job
    restart: unless-stopped
    command: >-
      ray start --address=ray-head:6379 --num-cpus=${WORKER_CPUS:-2}
      --object-store-memory=${OBJECT_STORE_BYTES:-1000000000} --block
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      replicas: ${WORKERS:-2}

  launcher:
    <<: *glucorl
    command: ["python", "launch.py", "train", "--address", "ray://ray-head:10001",
              "--method", "rl-scratch", "--patients", "adult#001", "--preset", "laptop",
              "--minutes", "15", "--quiet", "--out", "/runs/compose"]
    user: "${GLUCORL_UID:-1000}:${GLUCORL_GID:-1000}"
    volumes:
      - ./ray-auth.sh:/opt/glucorl/ray-auth.sh:ro
      - ray-auth:/ray-auth:ro
      - ${GLUCORL_RUNS:-../runs}:/runs         # only the launcher writes result files
    depends_on:
      ray-head:
        condition: service_healthy
      ray-worker:
        condition: service_started

volumes:
  ray-auth:                  # the cluster's Ray token (docker/ray-auth.sh); down --volumes drops it
