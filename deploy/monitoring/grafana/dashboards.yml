# The committed dashboards (deploy/monitoring/dashboards, mounted at /var/lib/grafana/dashboards).
apiVersion: 1
providers:
  - name: dexmode
    folder: DexMoDE
    type: file
    disableDeletion: true
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
