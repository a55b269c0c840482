# Grafana provisioning: the Prometheus that scrapes apex (deploy/prometheus.yml). Copy to
# /etc/grafana/provisioning/datasources/ and set the URL.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://localhost:9090
    isDefault: true
