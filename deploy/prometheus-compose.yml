# Prometheus inside the compose stack (deploy/docker-compose.yml): each role serves /metrics on
# port 9400 of its own container; the services are reached by their compose names, the scaled
# actors through DNS (the service name has one A record per replica).
# (deploy/prometheus.yml is the one for a local rpf-train run.)
global:
  scrape_interval: 5s
  scrape_timeout: 4s
scrape_configs:
  - job_name: replay
    static_configs: [{targets: ["replay:9400"]}]
  - job_name: learner
    static_configs: [{targets: ["learner:9400"]}]
  - job_name: eval
    static_configs: [{targets: ["eval:9400"]}]
  - job_name: actor
    dns_sd_configs:
      - names: [actor]
        type: A
        port: 9400
        refresh_interval: 10s
