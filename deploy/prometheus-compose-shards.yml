# Prometheus for the compose stack with two learner shards (deploy/docker-compose.shards.yml mounts
# it in place of prometheus-compose.yml): the same, and shard 1's /metrics on port 9401 of the
# learner's network namespace, which it shares.  More shards: learner:9400 + i for each.
global:
  scrape_interval: 5s
  scrape_timeout: 4s
scrape_configs:
  - job_name: replay
    static_configs: [{targets: ["replay:9400"]}]
  - job_name: learner
    static_configs: [{targets: ["learner:9400", "learner:9401"]}]
  - job_name: eval
    static_configs: [{targets: ["eval:9400"]}]
  - job_name: actor
    dns_sd_configs:
      - names: [actor]
        type: A
        port: 9400
        refresh_interval: 10s
