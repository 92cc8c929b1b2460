# A local Ray cluster (head + scalable workers) and a launcher that trains against it.
#
#   docker compose -f docker/docker-compose.yml up --build --scale ray-worker=3
#   dashboard: http://127.0.0.1:8265      results: ./runs/compose/ on the host
#   resume:    docker compose -f docker/docker-compose.yml run --rm launcher \
#                python launch.py train --address ray-head:6379 --resume /runs/compose
#
# Token authentication is set explicitly: off by default (the dashboard is published on the
# host's loopback only); RAY_AUTH_MODE=token RAY_AUTH_TOKEN=<secret> docker compose ... up
# turns it on for every node (the dashboard then asks for that token).
name: glucorl

x-glucorl: &glucorl
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: glucorl:latest
  shm_size: "2gb"            # Ray's object store lives in /dev/shm
  environment: &env
    RAY_AUTH_MODE: ${RAY_AUTH_MODE:-disabled}
    RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:-}
    RL_LOGGING_LEVEL: WARNING

services:
  ray-head:
    <<: *glucorl
    command: >-
      ray start --head --port=6379 --dashboard-host=0.0.0.0 --dashboard-port=8265
      --num-cpus=${HEAD_CPUS:-1} --block
    ports:
      - "127.0.0.1:8265:8265"
    healthcheck:
      test: ["CMD", "ray", "status", "--address", "127.0.0.1:6379"]
      interval: 5s
      timeout: 10s
      retries: 24

  ray-worker:
    <<: *glucorl
    command: ray start --address=ray-head:6379 --num-cpus=${WORKER_CPUS:-2} --block
    depends_on:
      ray-head:
        condition: service_healthy
    deploy:
      replicas: ${WORKERS:-2}

  launcher:
    <<: *glucorl
    command: ["python", "launch.py", "train", "--address", "ray-head:6379",
              "--method", "rl-scratch", "--patients", "adult#001", "--preset", "laptop",
              "--minutes", "15", "--quiet", "--out", "/runs/compose"]
    volumes:
      - ../runs:/runs         # only the launcher writes result files
    depends_on:
      ray-head:
        condition: service_healthy
      ray-worker:
        condition: service_started
