# Grafana provisioning: the Prometheus of deploy/prometheus/prometheus.yml as the default data source.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://127.0.0.1:9090
    isDefault: true
