# Loads the SACPlanner fleet dashboard (deploy/grafana/dashboards) at Grafana's start.
apiVersion: 1
providers:
  - name: sacplanner
    folder: SACPlanner
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
