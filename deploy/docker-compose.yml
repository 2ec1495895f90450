# A local cluster: one learner and N actors on a private network.
#
#   cp deploy/cmappo.env.example deploy/cmappo.env      # set CMAPPO_TOKEN
#   docker-compose -f deploy/docker-compose.yml build
#   docker-compose -f deploy/docker-compose.yml up -d --scale actor=4
#   docker-compose -f deploy/docker-compose.yml logs -f learner
#   curl -s http://127.0.0.1:9100/metrics | grep cmappo_policy_version
#
# Actors find the learner by its service name and reconnect by themselves
# when it restarts; the learner resumes from the checkpoints on its volume.
version: "3.8"

services:
  learner:
    image: ${CMAPPO_IMAGE:-cmappo:latest}
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    command:
      - learner
      - serve
      - --listen=0.0.0.0:50051
      - --metrics=0.0.0.0:9100
      - --run-dir=/data/run
      - --resume
      - --preset=${CMAPPO_PRESET:-default}
    env_file: ${CMAPPO_ENV_FILE:-cmappo.env}
    volumes:
      - runs:/data
    # Actors reach gRPC on the compose network; only the metrics are
    # published, and only on the host's loopback.
    expose:
      - "50051"
    ports:
      - "127.0.0.1:${CMAPPO_METRICS_PORT:-9100}:9100"
    restart: unless-stopped
    # SIGTERM: the learner finishes its update and writes a checkpoint.
    stop_grace_period: 60s

  actor:
    image: ${CMAPPO_IMAGE:-cmappo:latest}
    command:
      - actor
      - --connect=http://learner:50051
      - --envs=${CMAPPO_ENVS:-8}
    env_file: ${CMAPPO_ENV_FILE:-cmappo.env}
    depends_on:
      - learner
    restart: unless-stopped
    stop_grace_period: 10s
    healthcheck:
      disable: true

volumes:
  runs: {}
