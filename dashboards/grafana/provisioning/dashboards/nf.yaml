# Grafana dashboard provisioning (copy to /etc/grafana/provisioning/dashboards/).
# Mount or copy dashboards/grafana/dashboards/ to the path below.
apiVersion: 1
providers:
  - name: next-forcing
    orgId: 1
    folder: Next Forcing
    type: file
    disableDeletion: false
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/next-forcing
      foldersFromFilesStructure: false
