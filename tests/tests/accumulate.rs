//! Gradient accumulation (`parallel.accumulate = k`): world W × k
//! micro-batches trains on the same global batches as world W·k without
//! accumulation — same losses and gradient norms per step and parameters
//! within the DDP tolerances of ddp_tcp.rs — with ranks as threads and as
//! worker processes over TCP, shard = none and shard = optimizer. The real
//! `coordinator` / `worker` binaries, tiny preset, f32, 5 steps.

mod common;

use std::process::Command;
use std::time::Duration;

use common::*;

/// As ddp_tcp.rs: parameters after 5 steps, losses and grad norms per step.
const PARAM_TOL: f64 = 1e-5;
const LOSS_RTOL: f64 = 1e-6;
const GRAD_NORM_RTOL: f64 = 5e-5;

/// Per-step losses and norms of `a` and `b` agree, and so do the final parameters.
fn assert_equivalent(what: &str, a: &std::path::Path, b: &std::path::Path) {
    let (la, lb) = (step_log(a), step_log(b));
    assert_eq!((la.len(), lb.len()), (5, 5), "{what}: step logs {la:?} / {lb:?}");
    for (x, y) in la.iter().zip(&lb) {
        assert_eq!(x.step, y.step);
        assert!(rel(x.total, y.total) <= LOSS_RTOL, "{what}, step {}: total loss {} vs {}", x.step, x.total, y.total);
        assert!(rel(x.video, y.video) <= LOSS_RTOL, "{what}, step {}: video loss {} vs {}", x.step, x.video, y.video);
        assert!(
            rel(x.grad_norm, y.grad_norm) <= GRAD_NORM_RTOL,
            "{what}, step {}: grad norm {} vs {}",
            x.step,
            x.grad_norm,
            y.grad_norm
        );
    }
    let (d, at) = max_abs_diff(&final_weights(a), &final_weights(b));
    eprintln!("{what}: max |Δparam| {d:e} ({at})");
    assert!(d <= PARAM_TOL, "{what}: max |Δparam| {d:e} in {at}");
}

#[test]
fn world_w_times_accumulate_k_equals_world_w_k() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let job = |name: &str, ranks: Ranks, accumulate: usize, streams: usize, shard: &str| {
        TinyJob::new(&data, &tmp.path().join(name), ranks).batch(1).shard(shard).set(&[
            "optimizer.lr=2e-4",
            "parallel.bucket_mb=0.5",
            &format!("parallel.accumulate={accumulate}"),
            &format!("data.streams={streams}"),
        ])
    };
    // threads: world 1 × 2 micro-batches vs world 2
    let acc = job("w1-acc2", Ranks::Threads(1), 2, 2, "none").run();
    let wide = job("w2", Ranks::Threads(2), 1, 2, "none").run();
    let log = std::fs::read_to_string(acc.join("logs/rank-0.log")).unwrap_or_default()
        + &std::fs::read_to_string(acc.join("metrics.jsonl")).unwrap();
    assert!(log.contains("\"samples\":2"), "world 1 × 2 micro-batches of 1 is a global batch of 2 per step:\n{log}");
    assert_equivalent("world 1 × accumulate 2 vs world 2 (threads)", &acc, &wide);

    // worker processes over TCP, shard = optimizer: world 2 × 2 vs world 4 (threads)
    let tcp = job("tcp-w2-acc2", Ranks::Processes(2), 2, 4, "optimizer").run();
    let wide4 = job("w4", Ranks::Threads(4), 1, 4, "optimizer").run();
    let log0 = std::fs::read_to_string(tcp.join("logs/rank-0.log")).unwrap();
    assert!(log0.contains("world 2 (tcp)") && log0.contains("x 2 micro-batch(es)"), "{log0}");
    assert_equivalent("world 2 × accumulate 2 over TCP vs world 4, shard optimizer", &tcp, &wide4);
}

#[test]
fn accumulate_zero_and_streams_that_do_not_split_are_config_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let zero = TinyJob::new(&data, &tmp.path().join("zero"), Ranks::Threads(1)).set(&["parallel.accumulate=0"]);
    let (code, _, err) = common::run(&mut zero.command(), Duration::from_secs(240));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("parallel.accumulate = 0"), "{err}");
    // 2 streams cannot be cut into 4 micro-batches of whole streams
    let odd = TinyJob::new(&data, &tmp.path().join("odd"), Ranks::Threads(1))
        .set(&["parallel.accumulate=4", "data.streams=2"]);
    let mut cmd: Command = odd.command();
    let (code, _, err) = common::run(&mut cmd, Duration::from_secs(240));
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("accumulate = 4") && err.contains("multiple of 4 streams"), "{err}");
}
