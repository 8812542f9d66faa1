# Prometheus for docker/compose.yaml: scrapes the ispa replica's /metrics (port 9464).
# The series are listed in server/ispa_server/metrics.py (all prefixed ispa_).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: ispa
    static_configs:
      - targets: ["ispa:9464"]
  - job_name: prometheus
    static_configs:
      - targets: ["localhost:9090"]
