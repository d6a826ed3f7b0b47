# Prometheus Operator scrape settings for the RayJob in rayjob-paper-dmc.yaml.
#
# kube-prometheus-stack's Prometheus picks up only the PodMonitors its podMonitorSelector matches: by
# default those labelled `release: <the chart's Helm release name>`. Set `release` below to your release
# (kube-prometheus-stack here), or set prometheus.prometheusSpec.podMonitorSelectorNilUsesHelmValues=false
# to select every PodMonitor. The `selector` picks the RayJob's pods by their app.kubernetes.io/name.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: avtd-dist
  labels:
    app.kubernetes.io/name: avtd-dist
    release: kube-prometheus-stack
spec:
  # AVTD's metrics (docs/metrics.md), served by the SelectorActor on whichever pod Ray placed it (the head
  # or a worker): every pod of the cluster, head and workers, declares the avtd-metrics port and is
  # scraped. Only the selector's pod answers; the rest are down targets, so AvtdExporterDown fires only
  # when no target of a run is up.
  selector:
    matchLabels:
      app.kubernetes.io/name: avtd-dist
  podMetricsEndpoints:
    - port: avtd-metrics
      path: /metrics
      interval: 15s
      relabelings:
        # The alert rules and the dashboard select job=~"avtd.*".
        - targetLabel: job
          replacement: avtd
        - sourceLabels: [__meta_kubernetes_pod_label_ray_io_cluster]
          targetLabel: ray_cluster
---
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: avtd-dist-ray
  labels:
    app.kubernetes.io/name: avtd-dist
    release: kube-prometheus-stack
spec:
  # Ray's own metrics (tasks, actors, object store) from every pod of the cluster.
  selector:
    matchLabels:
      app.kubernetes.io/name: avtd-dist
  podMetricsEndpoints:
    - port: metrics
      path: /metrics
      interval: 30s
      relabelings:
        - targetLabel: job
          replacement: ray
