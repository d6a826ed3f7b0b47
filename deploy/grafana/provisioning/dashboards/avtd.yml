# Grafana provisioning: loads deploy/grafana/avtd-dashboard.json (mount deploy/grafana at /etc/avtd-grafana).
apiVersion: 1
providers:
  - name: avtd-dist
    type: file
    folder: avtd-dist
    allowUiUpdates: true
    options:
      path: /etc/avtd-grafana
      foldersFromFilesStructure: false
