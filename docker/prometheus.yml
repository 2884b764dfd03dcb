# Prometheus configuration for docker-compose.yml: scrapes the grasp service's
# /metrics over the compose network by its service name.
global:
  scrape_interval: 15s
  evaluation_interval: 15s

rule_files:
  - /etc/prometheus/prometheus-rules.yml

scrape_configs:
  - job_name: suction-grasp
    metrics_path: /metrics
    scrape_interval: 5s
    static_configs:
      - targets: ["suction-grasp:8000"]
        labels:
          service: suction-grasp
