# The run config every pod reads (/etc/nf/run.toml): worker/src/config.rs,
# one table per concern. `job.name` is the `job` label of every metric (the
# dashboards' $job); metrics.bind must be 0.0.0.0 to be scraped.
# tests/tests/deploy_config.rs checks this TOML with `worker train --print-config`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: nf-train-config
  labels:
    nf.dev/job: nf-train
data:
  run.toml: |
    [job]
    name = "nf-train"
    steps = 100000
    out_dir = "/ckpt/runs/nf-train"
    log_every = 50

    [model]
    preset = "small"

    [data]
    # pre-encoded latents (nf-dataset Parquet); s3:// needs credentials in the
    # environment (AWS_*), or data.store_options
    urls = ["s3://my-bucket/latents/"]
    frames = 8
    # a multiple of every world size the run may resume with
    streams = 64
    shuffle_buffer = 256
    prefetch = 4

    [optimizer]
    lr = 1e-4
    warmup_steps = 1000

    [parallel]
    batch_size = 4
    shard = "optimizer"

    [checkpoint]
    every = 500
    keep = 3

    [metrics]
    port = 9400
    bind = "0.0.0.0"
    # H100 bf16 dense matmul as measured with candle/cuBLAS (../shared/cuda/README.md);
    # 0 = measure at start-up
    peak_flops = 7.9e14
