apiVersion: 1
providers:
  - name: s2stream
    folder: s2stream
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
