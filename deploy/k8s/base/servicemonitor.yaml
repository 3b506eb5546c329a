# For the Prometheus Operator. Its Prometheus must select this object: with kube-prometheus-stack,
# add the label your release uses (e.g. release: kube-prometheus-stack) or set
# serviceMonitorSelectorNilUsesHelmValues=false. /metrics needs no API key.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: drivepi
  labels:
    app.kubernetes.io/name: drivepi
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: drivepi
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      scrapeTimeout: 10s
