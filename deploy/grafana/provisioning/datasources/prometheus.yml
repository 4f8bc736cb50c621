# The compose deployment's Prometheus, as Grafana's default data source.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: sacp-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
