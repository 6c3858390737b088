# The training stack on two cores: replay, learner, N actors, the periodic evaluator, Prometheus.
#
#   docker compose -f deploy/docker-compose.yml up -d --scale actor=2      (a Docker engine)
#   make deploy-test                                                       (this machine: podman, docs/deployment.md)
#   docker compose -f deploy/docker-compose.yml down                       (SIGTERM: final checkpoint, snapshot)
#
# Every variable below is optional (its default after ":-"):
#   RPF_IMAGE, RPF_BASE          the roles' image and, when compose builds it, deploy/Dockerfile's BASE
#   RPF_PROMETHEUS_IMAGE, RPF_PROMETHEUS_BASE   the same for Prometheus (docker.io/prom/prometheus works too)
#   RPF_REPLAY_LISTEN, RPF_LEARNER_LISTEN       Zenoh endpoints the two services listen on
#   RPF_REPLAY_CONNECT, RPF_LEARNER_CONNECT     Zenoh endpoints the learner and actors connect to; on another
#                                               host: tcp/SERVICE_HOST:7447 and :7448 (docs/distributed.md)
#   RPF_CPUS_REPLAY, _LEARNER, _ACTOR, _EVAL, _PROMETHEUS   cpusets: the learner alone on core 1, the rest on 0
#   RPF_PROMETHEUS_PORT          Prometheus's UI and API on the host, 127.0.0.1 only
#   RPF_SUBNET                   the stack's own network "rpf" (default 198.19.1.0/24, in the 198.18.0.0/15
#                                benchmarking range, so no traffic goes into a private range of someone else's)
#   RPF_SET                      more options for every role, last so they win, e.g.
#                                RPF_SET="--set learner.total_transitions=200000 --set agent.algo=dqn"
# Metrics: each role serves /metrics on port 9400 of its container (metrics.host/port);
# deploy/prometheus-compose.yml scrapes them by service name, the actors through DNS (one A record each).

x-role: &role
  image: ${RPF_IMAGE:-localhost/rpf-highway:latest}
  restart: unless-stopped
  networks: [rpf]
  logging:
    driver: json-file
    options: {max-size: 20m, max-file: "3"}

x-ready: &ready
  interval: 5s
  timeout: 5s
  retries: 3
  start_period: 180s           # a first start restores a snapshot of up to ~0.5 GB

services:
  replay:
    <<: *role
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        BASE: ${RPF_BASE:-docker.io/library/python:3.11-slim-bookworm}
    cpuset: "${RPF_CPUS_REPLAY:-0}"
    # The learner's batches come through shared memory instead of Zenoh when it shares replay's
    # /dev/shm (ipc) and host name (replay/batch_slots.py: same host = same host name and boot
    # id).  Measured here: its CPU per update fell from 3.4 to 2.6 ms, transitions/s rose ~30%.
    # Where the segment cannot be shared, batches go over Zenoh: nothing breaks.
    hostname: rpf-services
    ipc: shareable
    command: >-
      rpf-replay --set run_dir=/data/run
      --set transport.replay_listen=${RPF_REPLAY_LISTEN:-tcp/0.0.0.0:7447}
      --set metrics.host=0.0.0.0 --set metrics.port=9400 ${RPF_SET:-}
    volumes: [run:/data/run]
    healthcheck:
      <<: *ready
      test: [CMD, python, -m, rpf.deploy.healthcheck, replay, --run-dir, /data/run]
    stop_grace_period: 180s    # SIGTERM: the snapshot of the whole buffer is written first

  learner:
    <<: *role
    restart: on-failure        # exit 0 = total_transitions reached: it stays done
    cpuset: "${RPF_CPUS_LEARNER:-1}"
    hostname: rpf-services
    ipc: "service:replay"
    command: >-
      rpf-learner --resume --set run_dir=/data/run
      --set transport.replay_listen=${RPF_REPLAY_CONNECT:-tcp/replay:7447}
      --set transport.learner_listen=${RPF_LEARNER_LISTEN:-tcp/0.0.0.0:7448}
      --set metrics.host=0.0.0.0 --set metrics.port=9400 ${RPF_SET:-}
    volumes: [run:/data/run]
    depends_on:
      replay: {condition: service_healthy}
    healthcheck:
      <<: *ready
      test: [CMD, python, -m, rpf.deploy.healthcheck, learner, --run-dir, /data/run]
    stop_grace_period: 120s    # SIGTERM: the final checkpoint is written first

  actor:                       # scale with --scale actor=N; each replica derives its own actor id
    <<: *role
    cpuset: "${RPF_CPUS_ACTOR:-0}"
    entrypoint: [/app/deploy/actor_entrypoint.sh]
    command: >-
      --set transport.replay_listen=${RPF_REPLAY_CONNECT:-tcp/replay:7447}
      --set transport.learner_listen=${RPF_LEARNER_CONNECT:-tcp/learner:7448}
      --set metrics.host=0.0.0.0 --set metrics.port=9400 ${RPF_SET:-}
    depends_on:
      replay: {condition: service_healthy}
      learner: {condition: service_healthy}
    stop_grace_period: 30s

  eval:                        # evaluates every checkpoint the learner writes to the volume
    <<: *role
    cpuset: "${RPF_CPUS_EVAL:-0}"
    command: >-
      rpf-eval --watch /data/run --set run_dir=/data/run
      --set metrics.host=0.0.0.0 --set metrics.port=9400 ${RPF_SET:-}
    volumes: [run:/data/run]
    stop_grace_period: 60s

  prometheus:
    image: ${RPF_PROMETHEUS_IMAGE:-localhost/rpf-prometheus:latest}
    build:
      context: .
      dockerfile: Dockerfile.prometheus
      args:
        BASE: ${RPF_PROMETHEUS_BASE:-docker.io/library/debian:bookworm-slim}
    restart: unless-stopped
    networks: [rpf]
    cpuset: "${RPF_CPUS_PROMETHEUS:-0}"
    command: [--config.file=/etc/prometheus/prometheus.yml, --storage.tsdb.path=/prometheus,
              --web.listen-address=:9090]
    volumes:
      - ./prometheus-compose.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/prometheus
    ports: ["127.0.0.1:${RPF_PROMETHEUS_PORT:-9090}:9090"]
    stop_grace_period: 30s

networks:
  rpf:                         # the stack's own bridge, not the engine's default (podman: 10.88/10.89.0.0/16)
    ipam:
      config:
        - subnet: ${RPF_SUBNET:-198.19.1.0/24}

volumes:
  run: {}                      # the run directory: checkpoints, replay snapshot, status, eval results
  prometheus: {}
