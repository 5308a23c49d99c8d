# Prometheus scrape config for Next Forcing training jobs.
#
#   prometheus --config.file=deploy/prometheus/prometheus.yml
#   promtool check config deploy/prometheus/prometheus.yml
#
# Two ways to find the endpoints (keep the one your cluster uses); the
# Kubernetes variant is prometheus-k8s.yml.
# Every worker serves /metrics on metrics.port + local_rank (default 9400);
# the coordinator serves job-level metrics on --metrics-port (default 9399).
# Series carry `job` (the run's job.name, the dashboards' $job) and, for
# workers, `rank` (the dashboards' $rank).
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - rules/*.yml

scrape_configs:
  # 1. Slurm / bare metal: file_sd. `coordinator launch` and `coordinator
  #    serve` write <job.out_dir>/prometheus-targets.json (one group per
  #    rank, labels job and rank; written atomically). deploy/slurm/train.sbatch
  #    links it into targets/ as nf-<jobid>-workers.json and writes the
  #    coordinator's own target as nf-<jobid>-coordinator.json. Relative paths
  #    are resolved against this file's directory. A target's `job` label
  #    overrides job_name.
  - job_name: nf-train
    file_sd_configs:
      - files:
          - targets/*.json
        # the links are not watched through: re-read at least this often
        refresh_interval: 30s

  # 2. One host, fixed ports: `coordinator launch --workers 2` with the
  #    defaults (coordinator 9399, ranks 9400 + local rank).
  - job_name: nf-static
    static_configs:
      - targets: ['127.0.0.1:9399']
        labels: {job: nf-train, role: coordinator}
      - targets: ['127.0.0.1:9400']
        labels: {job: nf-train, rank: '0'}
      - targets: ['127.0.0.1:9401']
        labels: {job: nf-train, rank: '1'}
