# The stack's Prometheus (docker-compose.yml's service of that name), as the default data source.
apiVersion: 1
datasources:
  - name: Prometheus
    uid: a2pr-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # Match prometheus.yml's scrape interval, so that $__rate_interval covers 4 scrapes.
      timeInterval: 15s
