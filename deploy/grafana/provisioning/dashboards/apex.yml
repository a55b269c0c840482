# Grafana provisioning: loads deploy/grafana/dashboards/*.json. Copy to
# /etc/grafana/provisioning/dashboards/ and point `path` where the dashboards are.
apiVersion: 1
providers:
  - name: apex
    folder: apex
    type: file
    allowUiUpdates: true
    options:
      path: /etc/apex/grafana/dashboards
