# Prometheus of docker/compose.yaml: scrapes `policylib serve --metrics-port 9464`.
global:
  scrape_interval: 5s
scrape_configs:
  - job_name: policylib
    static_configs:
      - targets: ["policy-server:9464"]
