# Loads deploy/grafana/dashboards/*.json (mounted at /etc/grafana/dashboards) into folder "a2pr".
apiVersion: 1
providers:
  - name: a2pr
    folder: a2pr
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /etc/grafana/dashboards
      foldersFromFilesStructure: false
