# Helm values for prometheus-adapter (prometheus-community/prometheus-adapter): serves the custom
# metric the DrivePI HorizontalPodAutoscaler reads (deploy/k8s/base/hpa.yaml).
#   helm upgrade --install prometheus-adapter prometheus-community/prometheus-adapter -n monitoring \
#     -f deploy/k8s/addons/prometheus-adapter-values.yaml
#   kubectl get --raw "/apis/custom.metrics.k8s.io/v1beta1/namespaces/<ns>/pods/*/drivepi_queue_depth"
prometheus:
  # The Prometheus that scrapes the DrivePI ServiceMonitor (kube-prometheus-stack's default name).
  url: http://prometheus-operated.monitoring.svc
  port: 9090
rules:
  custom:
    # drivepi_queue_depth{queue="prefill"|"occupancy"|"trajectory"|"decode"} is a gauge read at each scrape: the
    # requests waiting in each engine queue. Per pod, the sum over queues, averaged over a minute so
    # one burst between two scrapes does not add a replica. Prometheus' ServiceMonitor scrape adds
    # the namespace and pod labels the adapter maps to Kubernetes objects.
    - seriesQuery: 'drivepi_queue_depth{namespace!="",pod!=""}'
      resources:
        overrides:
          namespace:
            resource: namespace
          pod:
            resource: pod
      name:
        matches: "^drivepi_queue_depth$"
        as: "drivepi_queue_depth"
      metricsQuery: 'sum(avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
