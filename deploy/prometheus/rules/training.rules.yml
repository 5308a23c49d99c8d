# Recording and alerting rules for Next Forcing training jobs.
#
# Metric names are DESIGN §6 (worker: nf_train_*, nf_step_*, ...; coordinator:
# nf_workers_alive, nf_restarts_total). Every series carries `job` (the run's
# job.name) and, for workers, `rank` (from the coordinator's file_sd targets,
# or the pod's completion index on Kubernetes).
#
# Checked by `promtool check rules` and unit-tested by `promtool test rules
# tests/training.rules.test.yml` (tests/tests/deploy_config.rs runs both).
#
# Thresholds are a starting point; the numbers that depend on the run
# (checkpoint interval, step time) are called out where they are used.
groups:
  - name: nf-training-recording
    rules:
      # Throughput. Every rank counts the *global* batch, so take max over
      # ranks, never sum (a sum would count the job world-size times).
      - record: job:nf_train_steps:rate1m
        expr: max by (job) (rate(nf_train_steps_total[1m]))
      - record: job:nf_train_samples:rate1m
        expr: max by (job) (rate(nf_train_samples_total[1m]))
      - record: job:nf_train_tokens:rate1m
        expr: max by (job) (rate(nf_train_tokens_total[1m]))

      # Loss per stream and depth (already rank-averaged by the trainer; the
      # max over ranks only drops the duplicate series). An MCP depth reads
      # 0 in a step that gave it no frames: those samples are dropped.
      - record: job:nf_train_loss:max
        expr: max by (job, stream, depth) (nf_train_loss > 0)
      # MCP-to-main loss ratio per depth (video stream).
      - record: job:nf_train_loss_mcp_to_main:ratio
        expr: |
          max by (job, depth) (nf_train_loss{stream="video", depth!="0"} > 0)
            / on (job) group_left
          max by (job) (nf_train_loss{stream="video", depth="0"})

      # Step time across ranks (histograms aggregate across ranks).
      - record: job:nf_step_duration_seconds:p50_5m
        expr: histogram_quantile(0.5, sum by (job, le) (rate(nf_step_duration_seconds_bucket[5m])))
      - record: job:nf_step_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, le) (rate(nf_step_duration_seconds_bucket[5m])))

      - record: job:nf_model_flops_utilization:avg
        expr: avg by (job) (nf_model_flops_utilization_ratio)

  # The series the alerts read are recorded in the alerts' own group:
  # rules of one group run in order, groups run concurrently.
  - name: nf-training-alerts
    rules:
      # Seconds per step a rank is busy on its own work: the step minus the
      # time it waited for communication (nf_comm_wait_seconds: with
      # parallel.overlap the collectives run during the backward, and only
      # what the backward did not hide is waited for). In a synchronous step
      # every rank's step time is the same (the fast ones wait for the
      # all-reduce), so this, not the step time, singles out a straggler.
      - record: rank:nf_busy_seconds_per_step:rate5m
        expr: |
          (
              rate(nf_step_duration_seconds_sum[5m])
            - rate(nf_comm_wait_seconds_sum[5m])
          ) / rate(nf_step_duration_seconds_count[5m])
      - record: job:nf_busy_seconds_per_step:median5m
        expr: quantile by (job) (0.5, rank:nf_busy_seconds_per_step:rate5m)

      # Age of the job's last checkpoint; the gauge is 0 until a rank has
      # saved once in this process.
      - record: job:nf_checkpoint_age_seconds
        expr: time() - max by (job) (nf_checkpoint_last_success_timestamp_seconds > 0)

      - alert: NfTrainingStalled
        # No optimizer step on any rank for 10 minutes while the workers are
        # still scraped (a finished job's targets go away, so it does not fire).
        expr: max by (job) (rate(nf_train_steps_total[5m])) == 0
        for: 10m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.job }}: no training step for 15 minutes"
          description: >-
            nf_train_steps_total has not advanced on any rank of {{ $labels.job }}.
            Look for a rank stuck in a collective (rank logs: "stuck in allreduce"),
            a data stall (nf_data_wait_seconds) or a hung checkpoint write.

      - alert: NfNonFiniteLoss
        # A step was skipped on every rank because a loss or gradient was
        # NaN/Inf. The job stops itself after job.max_nonfinite_steps in a row.
        expr: max by (job) (increase(nf_nonfinite_steps_total[10m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value | humanize }} non-finite steps in 10 minutes"
          description: >-
            Steps were skipped because a loss or gradient was not finite. Check the
            learning rate and grad norm panels; the job exits with code 5 after
            job.max_nonfinite_steps consecutive non-finite steps.

      - alert: NfStragglerRank
        # One rank's own work per step (step minus collective wait) is 30%
        # above the job's median for 10 minutes. With world size 2 the median
        # is the mean of the two, so a rank 1.9x slower than its peer fires.
        expr: |
          rank:nf_busy_seconds_per_step:rate5m
            > on (job) group_left
          1.3 * job:nf_busy_seconds_per_step:median5m
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: rank {{ $labels.rank }} is a straggler"
          description: >-
            Rank {{ $labels.rank }} ({{ $labels.instance }}) is busy
            {{ $value | humanizeDuration }} per step, more than 1.3x the job's median;
            every other rank waits for it in the all-reduce. Check its node
            (thermal throttling, a noisy neighbour, slow storage: nf_data_wait_seconds).

      - alert: NfCheckpointTooOld
        # Set the threshold to a few checkpoint intervals: checkpoint.every
        # steps x the step time (job:nf_step_duration_seconds:p50_5m).
        expr: job:nf_checkpoint_age_seconds > 7200
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: last checkpoint {{ $value | humanizeDuration }} ago"
          description: >-
            No successful checkpoint for over 2 hours; a failure now loses that
            much training. nf_checkpoint_failures_total counts failed saves.

      - alert: NfNoCheckpointYet
        # The gauge stays 0 until this process's first successful save.
        expr: max by (job) (nf_checkpoint_last_success_timestamp_seconds) == 0
        for: 2h
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: no checkpoint in the 2 hours since start"
          description: >-
            The workers have run for 2 hours without a successful checkpoint
            (checkpoint.every may be too large, or saves fail: see
            nf_checkpoint_failures_total and the rank-0 log).

      - alert: NfDataRowsSkipped
        # Unusable rows are skipped and counted (nf-dataset SkipReason); a
        # steady trickle means a corrupt shard or a schema mismatch.
        expr: sum by (job, reason) (increase(nf_data_skipped_rows_total[15m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value | humanize }} data rows skipped ({{ $labels.reason }}) in 15 minutes"
          description: >-
            The loaders skipped rows with reason {{ $labels.reason }}. The rank logs
            name the file, row group and row of each.

      - alert: NfWorkersMissing
        # The coordinator's view: fewer workers running/connected than the
        # job had at its peak over the last hour, for 5 minutes.
        expr: nf_workers_alive < max_over_time(nf_workers_alive[1h])
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: {{ $value }} workers alive"
          description: >-
            Fewer workers are alive than earlier in this job. The coordinator restarts
            the job (nf_restarts_total) up to --max-restarts.
