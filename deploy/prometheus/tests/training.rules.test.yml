# promtool test rules deploy/prometheus/tests/training.rules.test.yml
# Synthetic series for every alert: one case where it fires, one where it
# must not. Series use 1m samples; `job`/`rank` labels as the scrape config sets them.
rule_files:
  - ../rules/training.rules.yml

evaluation_interval: 1m

tests:
  # --- training stalled -------------------------------------------------
  - name: stalled job fires after 10 minutes without a step; a healthy one does not
    interval: 1m
    input_series:
      # steps advance for 5 minutes, then stop
      - series: 'nf_train_steps_total{job="stuck", rank="0", instance="n1:9400"}'
        values: '0+10x5 50x30'
      - series: 'nf_train_steps_total{job="stuck", rank="1", instance="n1:9401"}'
        values: '0+10x5 50x30'
      - series: 'nf_train_steps_total{job="ok", rank="0", instance="n2:9400"}'
        values: '0+10x35'
    alert_rule_test:
      - eval_time: 12m
        alertname: NfTrainingStalled
        exp_alerts: []          # rate over 5m is 0 from minute 10; not yet 10m pending
      - eval_time: 25m
        alertname: NfTrainingStalled
        exp_alerts:
          - exp_labels: {severity: critical, job: stuck}
            exp_annotations:
              summary: "stuck: no training step for 15 minutes"
              description: >-
                nf_train_steps_total has not advanced on any rank of stuck.
                Look for a rank stuck in a collective (rank logs: "stuck in allreduce"),
                a data stall (nf_data_wait_seconds) or a hung checkpoint write.

  # --- non-finite loss --------------------------------------------------
  - name: a skipped non-finite step fires; none does not
    interval: 1m
    input_series:
      - series: 'nf_nonfinite_steps_total{job="nan", rank="0"}'
        values: '0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
      - series: 'nf_nonfinite_steps_total{job="nan", rank="1"}'
        values: '0 0 0 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1'
      - series: 'nf_nonfinite_steps_total{job="fine", rank="0"}'
        values: '0x20'
    alert_rule_test:
      - eval_time: 5m
        alertname: NfNonFiniteLoss
        exp_alerts:
          - exp_labels: {severity: warning, job: nan}
            exp_annotations:
              summary: "nan: 1 non-finite steps in 10 minutes"
              description: >-
                Steps were skipped because a loss or gradient was not finite. Check the
                learning rate and grad norm panels; the job exits with code 5 after
                job.max_nonfinite_steps consecutive non-finite steps.
      - eval_time: 19m        # the 10m window has moved past the skip
        alertname: NfNonFiniteLoss
        exp_alerts: []

  # --- straggler --------------------------------------------------------
  # Four ranks, 1 s steps. Ranks 0-2 work 0.5 s and wait 0.5 s for the
  # all-reduce; rank 3 works 0.95 s and waits 0.05 s.
  - name: a rank busy well above the median is a straggler
    interval: 1m
    input_series:
      - series: 'nf_step_duration_seconds_sum{job="j", rank="0", instance="a:9400"}'
        values: '0+60x30'
      - series: 'nf_step_duration_seconds_count{job="j", rank="0", instance="a:9400"}'
        values: '0+60x30'
      - series: 'nf_comm_wait_seconds_sum{job="j", rank="0", instance="a:9400"}'
        values: '0+30x30'
      - series: 'nf_step_duration_seconds_sum{job="j", rank="1", instance="a:9401"}'
        values: '0+60x30'
      - series: 'nf_step_duration_seconds_count{job="j", rank="1", instance="a:9401"}'
        values: '0+60x30'
      - series: 'nf_comm_wait_seconds_sum{job="j", rank="1", instance="a:9401"}'
        values: '0+30x30'
      - series: 'nf_step_duration_seconds_sum{job="j", rank="2", instance="b:9400"}'
        values: '0+60x30'
      - series: 'nf_step_duration_seconds_count{job="j", rank="2", instance="b:9400"}'
        values: '0+60x30'
      - series: 'nf_comm_wait_seconds_sum{job="j", rank="2", instance="b:9400"}'
        values: '0+30x30'
      - series: 'nf_step_duration_seconds_sum{job="j", rank="3", instance="b:9401"}'
        values: '0+60x30'
      - series: 'nf_step_duration_seconds_count{job="j", rank="3", instance="b:9401"}'
        values: '0+60x30'
      - series: 'nf_comm_wait_seconds_sum{job="j", rank="3", instance="b:9401"}'
        values: '0+3x30'
    promql_expr_test:
      - expr: rank:nf_busy_seconds_per_step:rate5m{rank="3"}
        eval_time: 10m
        exp_samples:
          - labels: 'rank:nf_busy_seconds_per_step:rate5m{job="j", rank="3", instance="b:9401"}'
            value: 0.95
      - expr: job:nf_busy_seconds_per_step:median5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:nf_busy_seconds_per_step:median5m{job="j"}'
            value: 0.5
    alert_rule_test:
      - eval_time: 8m
        alertname: NfStragglerRank
        exp_alerts: []        # pending: not 10m yet
      - eval_time: 20m
        alertname: NfStragglerRank
        exp_alerts:
          - exp_labels: {severity: warning, job: j, rank: "3", instance: "b:9401"}
            exp_annotations:
              summary: "j: rank 3 is a straggler"
              description: >-
                Rank 3 (b:9401) is busy 950ms per step, more than 1.3x the job's median;
                every other rank waits for it in the all-reduce. Check its node
                (thermal throttling, a noisy neighbour, slow storage: nf_data_wait_seconds).

  - name: equal ranks are no stragglers
    interval: 1m
    input_series:
      - series: 'nf_step_duration_seconds_sum{job="j", rank="0"}'
        values: '0+60x30'
      - series: 'nf_step_duration_seconds_count{job="j", rank="0"}'
        values: '0+60x30'
      - series: 'nf_comm_wait_seconds_sum{job="j", rank="0"}'
        values: '0+20x30'
      - series: 'nf_step_duration_seconds_sum{job="j", rank="1"}'
        values: '0+60x30'
      - series: 'nf_step_duration_seconds_count{job="j", rank="1"}'
        values: '0+60x30'
      - series: 'nf_comm_wait_seconds_sum{job="j", rank="1"}'
        values: '0+22x30'
    alert_rule_test:
      - eval_time: 25m
        alertname: NfStragglerRank
        exp_alerts: []

  # --- checkpoints ------------------------------------------------------
  # promtool evaluates time() from 0: a checkpoint saved at t = 60 s is
  # 2h04m old at 2h05m.
  - name: checkpoint older than 2 hours fires; a fresh one does not
    interval: 1m
    input_series:
      - series: 'nf_checkpoint_last_success_timestamp_seconds{job="old", rank="0"}'
        values: '0 60x200'
      - series: 'nf_checkpoint_last_success_timestamp_seconds{job="fresh", rank="0"}'
        values: '0 60 120 180+60x200'
    promql_expr_test:
      - expr: job:nf_checkpoint_age_seconds{job="old"}
        eval_time: 10m
        exp_samples:
          - labels: 'job:nf_checkpoint_age_seconds{job="old"}'
            value: 540
    alert_rule_test:
      - eval_time: 1h
        alertname: NfCheckpointTooOld
        exp_alerts: []
      - eval_time: 2h5m
        alertname: NfCheckpointTooOld
        exp_alerts:
          - exp_labels: {severity: warning, job: old}
            exp_annotations:
              summary: "old: last checkpoint 2h 4m 0s ago"
              description: >-
                No successful checkpoint for over 2 hours; a failure now loses that
                much training. nf_checkpoint_failures_total counts failed saves.

  - name: a job that never checkpoints fires after 2 hours
    interval: 1m
    input_series:
      - series: 'nf_checkpoint_last_success_timestamp_seconds{job="never", rank="0"}'
        values: '0x200'
    alert_rule_test:
      - eval_time: 1h
        alertname: NfNoCheckpointYet
        exp_alerts: []
      - eval_time: 2h1m
        alertname: NfNoCheckpointYet
        exp_alerts:
          - exp_labels: {severity: warning, job: never}
            exp_annotations:
              summary: "never: no checkpoint in the 2 hours since start"
              description: >-
                The workers have run for 2 hours without a successful checkpoint
                (checkpoint.every may be too large, or saves fail: see
                nf_checkpoint_failures_total and the rank-0 log).
      - eval_time: 2h1m
        alertname: NfCheckpointTooOld     # age is undefined until the first save
        exp_alerts: []

  # --- data -------------------------------------------------------------
  - name: skipped rows fire per reason, summed over ranks
    interval: 1m
    input_series:
      - series: 'nf_data_skipped_rows_total{job="j", rank="0", reason="nonfinite"}'
        values: '0 0 2 2 2'
      - series: 'nf_data_skipped_rows_total{job="j", rank="1", reason="nonfinite"}'
        values: '0 0 1 1 1'
      - series: 'nf_data_skipped_rows_total{job="j", rank="0", reason="decode_error"}'
        values: '0 0 0 0 0'
    alert_rule_test:
      - eval_time: 4m
        alertname: NfDataRowsSkipped
        exp_alerts:
          - exp_labels: {severity: warning, job: j, reason: nonfinite}
            exp_annotations:
              summary: "j: 3 data rows skipped (nonfinite) in 15 minutes"
              description: >-
                The loaders skipped rows with reason nonfinite. The rank logs
                name the file, row group and row of each.

  # --- coordinator ------------------------------------------------------
  - name: fewer workers than before fires after 5 minutes
    interval: 1m
    input_series:
      - series: 'nf_workers_alive{job="j", role="coordinator"}'
        values: '4x10 3x10'
    alert_rule_test:
      - eval_time: 9m
        alertname: NfWorkersMissing
        exp_alerts: []
      - eval_time: 17m
        alertname: NfWorkersMissing
        exp_alerts:
          - exp_labels: {severity: warning, job: j, role: coordinator}
            exp_annotations:
              summary: "j: 3 workers alive"
              description: >-
                Fewer workers are alive than earlier in this job. The coordinator restarts
                the job (nf_restarts_total) up to --max-restarts.

  # --- recording rules --------------------------------------------------
  - name: throughput is the max over ranks, ratios per depth
    interval: 1m
    input_series:
      - series: 'nf_train_samples_total{job="j", rank="0"}'
        values: '0+120x10'
      - series: 'nf_train_samples_total{job="j", rank="1"}'
        values: '0+120x10'
      - series: 'nf_train_loss{job="j", rank="0", stream="video", depth="0"}'
        values: '2x10'
      - series: 'nf_train_loss{job="j", rank="0", stream="video", depth="1"}'
        values: '3x10'
      - series: 'nf_train_loss{job="j", rank="0", stream="video", depth="3"}'
        values: '0x10'    # never had frames: no ratio
    promql_expr_test:
      - expr: job:nf_train_samples:rate1m
        eval_time: 5m
        exp_samples:
          - labels: 'job:nf_train_samples:rate1m{job="j"}'
            value: 2
      - expr: job:nf_train_loss_mcp_to_main:ratio
        eval_time: 5m
        exp_samples:
          - labels: 'job:nf_train_loss_mcp_to_main:ratio{job="j", depth="1"}'
            value: 1.5
