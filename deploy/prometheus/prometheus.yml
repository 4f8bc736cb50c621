# Prometheus for the compose deployment (profile monitoring, docs/deploy.md "Monitoring").
# Every SACPlanner container serves /metrics on 9464 (SACP_METRICS__PORT) inside the
# internal network `edge`; Docker's DNS answers a service name with one address per
# replica, so a scaled service (edge workers, sim robots) is scraped replica by replica.
global:
  scrape_interval: 5s
  evaluation_interval: 15s

scrape_configs:
  - job_name: sacplanner
    metrics_path: /metrics
    dns_sd_configs:
      - names: [costmap, waypoint, inference, edge, sim-robot]
        type: A
        port: 9464
        refresh_interval: 15s
    relabel_configs:
      # The compose service a replica belongs to, as a label of its own.
      - source_labels: [__meta_dns_name]
        target_label: compose_service
