# Grafana datasource provisioning (copy to /etc/grafana/provisioning/datasources/).
# Every panel of dashboards/grafana/dashboards/*.json references this uid,
# so the dashboards need no import-time datasource inputs.
apiVersion: 1
datasources:
  - name: Prometheus (Next Forcing)
    uid: nf-prometheus
    type: prometheus
    access: proxy
    # the Prometheus of deploy/prometheus/ (Grafana expands $VAR / ${VAR}
    # here, e.g. url: ${NF_PROMETHEUS_URL}, but has no default syntax)
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # match the scrape interval of deploy/prometheus/prometheus.yml, so
      # $__rate_interval covers at least four scrapes
      timeInterval: 15s
      httpMethod: POST
