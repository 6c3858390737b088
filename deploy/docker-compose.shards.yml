# Two learner shards (issue 27, docs/distributed.md "Learner shards"): an override of
# docker-compose.yml that adds learner shard 1; every role must be told the shard count too:
#
#   RPF_SET="--set learner.shards=2" docker compose -f deploy/docker-compose.yml \
#       -f deploy/docker-compose.shards.yml up -d --scale actor=2
#
# Shard 1 shares the learner container's network namespace (network_mode), so it listens on
# learner_listen's port + 1 (7449) where actors look for it (tcp/learner:7449), and replay's
# /dev/shm (ipc) for its batches; with its own host name the service sends them over Zenoh
# instead (replay/batch_slots.py: same host = same host name and boot id).  More shards: one
# such service per index i (`--shard i/N`, port 7448 + i).  Cores: shard 1 on core 0 with the
# actors (RPF_CPUS_LEARNER_1), the learner keeps core 1.  Prometheus scrapes shard 1 too
# (prometheus-compose-shards.yml, mounted in place of prometheus-compose.yml).
services:
  prometheus:
    volumes:
      - ./prometheus-compose-shards.yml:/etc/prometheus/prometheus.yml:ro
      - prometheus:/prometheus
  learner-1:
    image: ${RPF_IMAGE:-localhost/rpf-highway:latest}
    restart: on-failure        # exit 0 = total_transitions reached: it stays done
    network_mode: "service:learner"
    ipc: "service:replay"
    cpuset: "${RPF_CPUS_LEARNER_1:-0}"
    logging:
      driver: json-file
      options: {max-size: 20m, max-file: "3"}
    command: >-
      rpf-learner --resume --shard 1/2 --set run_dir=/data/run
      --set transport.replay_listen=${RPF_REPLAY_CONNECT:-tcp/replay:7447}
      --set transport.learner_listen=${RPF_LEARNER_LISTEN:-tcp/0.0.0.0:7448}
      --set metrics.host=0.0.0.0 --set metrics.port=9401 ${RPF_SET:-}
    volumes: [run:/data/run]
    depends_on:
      replay: {condition: service_healthy}
      learner: {condition: service_healthy}
    healthcheck:
      interval: 5s
      timeout: 5s
      retries: 3
      start_period: 180s
      test: [CMD, python, -m, rpf.deploy.healthcheck, learner-1, --run-dir, /data/run]
    stop_grace_period: 120s    # SIGTERM: the final checkpoint is written first
