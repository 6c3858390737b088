# Prometheus for a local `rpf-train` run on this machine (docs/metrics.md):
#   prometheus --config.file=deploy/prometheus.yml --storage.tsdb.path=runs/prometheus \
#              --web.listen-address=127.0.0.1:9090
# The targets are the ports rpf-train gives its processes with the default
# metrics.base_port 9400 (common/config.py MetricsConfig): replay +0, learner +1, eval +2,
# rpf-train itself +3, actor i +10+i (two actors here: add a target per extra actor), learner
# shard i > 0 +200+i (with learner.shards = 2: add "127.0.0.1:9601" to rpf-learner).
# The job names are what deploy/rules.yml's target-down alert matches (rpf-*).
global:
  scrape_interval: 5s
  scrape_timeout: 5s
  evaluation_interval: 5s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: rpf-replay
    static_configs:
      - targets: ["127.0.0.1:9400"]
  - job_name: rpf-learner
    static_configs:
      - targets: ["127.0.0.1:9401"]
  - job_name: rpf-eval
    static_configs:
      - targets: ["127.0.0.1:9402"]
  - job_name: rpf-train
    static_configs:
      - targets: ["127.0.0.1:9403"]
  - job_name: rpf-actor
    static_configs:
      - targets: ["127.0.0.1:9410", "127.0.0.1:9411"]
