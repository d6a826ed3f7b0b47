# Prometheus for avtd-dist: scrapes the AVTD exporter and evaluates the alert rules beside this file.
# Check it with: promtool check config deploy/prometheus/prometheus.yml
global:
  # Evaluations arrive every `eval_every` env steps; 15s is fine-grained enough for the operator
  # metrics (updates, rate-limiter waits) that change continuously.
  scrape_interval: 15s
  evaluation_interval: 15s
  external_labels:
    project: avtd-dist

rule_files:
  - avtd.rules.yml

scrape_configs:
  # A run on this machine: `avtd-dist train --service.metrics-port 9464` (serial or Ray backend).
  - job_name: avtd
    static_configs:
      - targets: ["127.0.0.1:9464"]

  # Ray's own metrics (actors, object store, tasks); the Ray head writes this file-based
  # service-discovery file listing every node's metrics agent.
  - job_name: ray
    file_sd_configs:
      - files: ["/tmp/ray/prom_metrics_service_discovery.json"]

  # On a `ray up` cluster the SelectorActor serves /metrics on whichever node Ray placed it: point the
  # avtd target at that node (deploy/README.md says how to find it). On Kubernetes, the Prometheus
  # Operator scrapes every pod of the Ray cluster through the PodMonitors in
  # deploy/kuberay/podmonitor.yaml instead of this file.
