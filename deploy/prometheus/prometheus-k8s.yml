# Prometheus scrape config for Next Forcing jobs on Kubernetes (the
# manifests of deploy/k8s/), for a Prometheus running in the cluster.
#
#   promtool check config deploy/prometheus/prometheus-k8s.yml
#
# Debian's prometheus/promtool are built without Kubernetes service
# discovery; tests/tests/deploy_config.rs then checks this file with the
# kubernetes_sd block swapped for a static one (relabelling included).
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - rules/*.yml

scrape_configs:
  # Pods annotated as in deploy/k8s/ (prometheus.io/scrape,
  #    prometheus.io/port, prometheus.io/path) with the labels nf.dev/job and
  #    nf.dev/role. The Indexed Job's completion index is the worker's rank
  #    (one pod per GPU). Needs RBAC to list pods (in-cluster service account).
  - job_name: nf-k8s
    kubernetes_sd_configs:
      - role: pod
    relabel_configs:
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_scrape]
        action: keep
        regex: 'true'
      # one target per pod: the annotated port on the pod IP
      - source_labels: [__address__, __meta_kubernetes_pod_annotation_prometheus_io_port]
        action: replace
        regex: '([^:]+)(?::\d+)?;(\d+)'
        replacement: '$1:$2'
        target_label: __address__
      - source_labels: [__meta_kubernetes_pod_annotation_prometheus_io_path]
        action: replace
        regex: '(.+)'
        target_label: __metrics_path__
      - source_labels: [__meta_kubernetes_pod_label_nf_dev_job]
        action: replace
        regex: '(.+)'
        target_label: job
      - source_labels: [__meta_kubernetes_pod_label_nf_dev_role]
        action: replace
        target_label: role
      - source_labels: [__meta_kubernetes_pod_annotation_batch_kubernetes_io_job_completion_index]
        action: replace
        regex: '(.+)'
        target_label: rank
      - source_labels: [__meta_kubernetes_namespace]
        target_label: namespace
      - source_labels: [__meta_kubernetes_pod_name]
        target_label: pod
      - source_labels: [__meta_kubernetes_pod_node_name]
        target_label: node
