//! DDP and resume equivalence with the ranks as worker processes over the
//! TCP collective (`coordinator launch --cpu --workers 2`), the real
//! binaries on configs/tiny-cpu.toml (tiny preset, f32, 8×8 synthetic
//! latents). worker/tests/ddp_threads.rs is the same with ranks as threads
//! of one process.
//!
//! - `tcp_world_two_equals_world_one_with_the_same_global_batch` — world 1
//!   with batch 2 vs two worker processes with batch 1 each, for shard =
//!   none and shard = optimizer: final parameters within 1e-5, and the loss
//!   and gradient norm of every step; then the TCP runs against the thread
//!   backend at world 2: the same bits (both sum in rank order). Five jobs,
//!   about 15 s on 2 cores.
//! - `tcp_resume_after_five_steps_equals_ten_straight` — two worker
//!   processes, shard = optimizer: 10 steps straight vs 5, exit, a new job
//!   resuming for 5 more: identical parameters, optimizer shards, data cursor
//!   and losses of steps 6..10. About 10 s.

mod common;

use common::*;

/// World 1 vs world 2 parameters after 5 steps (the bound).
const PARAM_TOL: f64 = 1e-5;
/// Relative, per step. The summed loss values differ by f32 rounding of
/// the per-sample losses (seen: ≤ 1e-7 relative).
const LOSS_RTOL: f64 = 1e-6;
/// Relative, per step. Summing two per-sample gradients instead of
/// backpropagating one batch of two rounds differently, and some tensors'
/// gradients are sums of many cancelling token contributions, so the norm
/// moves more than the loss (seen: up to 9.5e-6 on a 2-core Xeon). An
/// averaging bug moves it by tens of percent.
const GRAD_NORM_RTOL: f64 = 5e-5;

#[test]
fn tcp_world_two_equals_world_one_with_the_same_global_batch() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    // The default learning rate (2e-4): Adam turns last-bit gradient
    // differences of near-zero gradients into parameter differences ∝ lr
    // (see ddp_threads.rs). Buckets of 0.5 MiB (131 072 values): the tiny
    // model's ~499k parameters travel in 4 buckets, the last one padded.
    let job = |name: &str, ranks: Ranks, batch: usize, shard: &str| {
        TinyJob::new(&data, &tmp.path().join(name), ranks)
            .batch(batch)
            .shard(shard)
            .set(&["optimizer.lr=2e-4", "parallel.bucket_mb=0.5"])
    };
    let w1 = job("w1", Ranks::Threads(1), 2, "none").run();
    let tcp = job("tcp", Ranks::Processes(2), 1, "none").run();
    let tcp_sharded = job("tcp-sharded", Ranks::Processes(2), 1, "optimizer").run();

    // The processes really ran over TCP, two of them.
    for (out, shard) in [(&tcp, "none"), (&tcp_sharded, "optimizer")] {
        let log0 = std::fs::read_to_string(out.join("logs/rank-0.log")).unwrap();
        assert!(log0.contains("world 2 (tcp)"), "shard {shard}: rank 0 did not train at world 2 over TCP:\n{log0}");
        assert!(out.join("logs/rank-1.log").is_file(), "shard {shard}: no rank 1 log");
    }
    let st = nf_worker::checkpoint::read_train_state(&latest_checkpoint(&tcp_sharded)).unwrap();
    assert_eq!((st.step, st.world), (5, 2));
    for r in 0..2 {
        let f = latest_checkpoint(&tcp_sharded).join(nf_worker::checkpoint::optimizer_file(r, 2));
        assert!(f.is_file(), "{} is missing", f.display());
    }

    // Adam is nearly invariant to the gradient's scale, so the parameters
    // alone would hide an averaging bug: the losses and the gradient norm of
    // every step must agree too.
    let (l1, l2, l2s) = (step_log(&w1), step_log(&tcp), step_log(&tcp_sharded));
    assert_eq!(l1.len(), 5, "world 1 log: {l1:?}");
    assert_eq!(l2.len(), 5, "world 2 (TCP, shard none) log: {l2:?}");
    assert_eq!(l2s.len(), 5, "world 2 (TCP, shard optimizer) log: {l2s:?}");
    let (mut worst_loss, mut worst_norm) = (0f64, 0f64);
    for ((a, b), c) in l1.iter().zip(&l2).zip(&l2s) {
        assert_eq!((a.step, b.step, c.step), (a.step, a.step, a.step));
        for (what, x, y) in [("total loss", a.total, b.total), ("video loss", a.video, b.video)] {
            assert!(rel(x, y) <= LOSS_RTOL, "step {}: {what} {x} (world 1) vs {y} (world 2 over TCP)", a.step);
            worst_loss = worst_loss.max(rel(x, y));
        }
        assert!(
            rel(a.grad_norm, b.grad_norm) <= GRAD_NORM_RTOL,
            "step {}: grad norm {} (world 1) vs {} (world 2 over TCP)",
            a.step,
            a.grad_norm,
            b.grad_norm
        );
        worst_norm = worst_norm.max(rel(a.grad_norm, b.grad_norm));
        // shard = optimizer sums the norm shard by shard as shard = none does
        assert_eq!((b.total, b.grad_norm), (c.total, c.grad_norm), "step {}: shard none vs optimizer", a.step);
    }

    let one = final_weights(&w1);
    let two = final_weights(&tcp);
    let two_sharded = final_weights(&tcp_sharded);
    let (d, at) = max_abs_diff(&one, &two);
    let (ds, ats) = max_abs_diff(&one, &two_sharded);
    eprintln!(
        "world 1 vs 2 over TCP: max |Δparam| {d:e} (shard none, {at}), {ds:e} (shard optimizer, {ats}); \
         max relative Δ loss {worst_loss:e}, Δ grad norm {worst_norm:e}"
    );
    assert!(d <= PARAM_TOL, "world 1 vs world 2 over TCP (shard none): max |Δ| {d:e} in {at}");
    assert!(ds <= PARAM_TOL, "world 1 vs world 2 over TCP (shard optimizer): max |Δ| {ds:e} in {ats}");
    assert_bitwise_equal("TCP shard none vs shard optimizer", &two, &two_sharded);
    // and training moved the parameters well beyond the tolerance (5 warm-up
    // steps of tiny-cpu.toml's 10 move each by at most Σ lr ≈ 3e-4)
    let init =
        nf_model::WanModel::init(&nf_model::ModelConfig::tiny(), 0, candle_core::DType::F32, &candle_core::Device::Cpu)
            .unwrap()
            .params
            .tensors();
    let (moved, _) = max_abs_diff(&init, &one);
    eprintln!("max |Δparam| over the 5 steps: {moved:e}");
    assert!(moved > 10.0 * PARAM_TOL, "5 steps hardly changed the parameters: max |Δ| {moved:e}");

    // TCP and threads at world 2: the same arithmetic, the same bits.
    for (shard, tcp_out) in [("none", &tcp), ("optimizer", &tcp_sharded)] {
        let threads = job(&format!("threads-{shard}"), Ranks::Threads(2), 1, shard).run();
        assert_bitwise_equal(
            &format!("world 2, shard {shard}: TCP vs threads"),
            &final_weights(tcp_out),
            &final_weights(&threads),
        );
        let (a, b) = (step_log(tcp_out), step_log(&threads));
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(
                (x.total, x.grad_norm),
                (y.total, y.grad_norm),
                "shard {shard}, step {}: TCP vs threads",
                x.step
            );
        }
        assert_eq!(a.len(), b.len());
    }
}

#[test]
fn tcp_resume_after_five_steps_equals_ten_straight() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let job = |name: &str, steps: u64| {
        TinyJob::new(&data, &tmp.path().join(name), Ranks::Processes(2)).shard("optimizer").steps(steps)
    };
    let straight = job("straight", 10).run();
    let resumed = job("resumed", 5).run();
    let first = latest_checkpoint(&resumed);
    assert!(first.ends_with("step-00000005"), "{}", first.display());
    job("resumed", 10).run();
    let log0 = std::fs::read_to_string(resumed.join("logs/rank-0.log")).unwrap();
    assert!(
        log0.contains("resumed from") && log0.contains("at step 5"),
        "the second job did not resume at step 5:\n{log0}"
    );

    let (ca, cb) = (latest_checkpoint(&straight), latest_checkpoint(&resumed));
    assert_bitwise_equal(
        "parameters, 10 straight vs 5 + 5 resumed",
        &final_weights(&straight),
        &final_weights(&resumed),
    );
    for r in 0..2 {
        let f = nf_worker::checkpoint::optimizer_file(r, 2);
        let (x, y) = (tensors(&ca.join(&f)), tensors(&cb.join(&f)));
        assert_eq!(x.keys().len(), 4, "{f}: {:?}", x.keys());
        assert_bitwise_equal(&format!("{f} (master, exp_avg, exp_avg_sq, step)"), &x, &y);
    }
    let (sa, sb) =
        (nf_worker::checkpoint::read_train_state(&ca).unwrap(), nf_worker::checkpoint::read_train_state(&cb).unwrap());
    assert_eq!((sa.step, sb.step), (10, 10));
    assert_eq!(sa.data_cursor, sb.data_cursor, "data cursors differ");
    assert_eq!((sa.samples_seen, sa.tokens_seen), (sb.samples_seen, sb.tokens_seen));
    // the resumed job's steps 6..10 saw the same data and draws: the same losses
    let (a, b) = (step_log(&straight), step_log(&resumed));
    assert_eq!((a.len(), b.len()), (10, 10), "one metrics line per step, appended across the resume");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!((x.step, x.total, x.grad_norm), (y.step, y.total, y.grad_norm), "step {}", x.step);
    }
}

/// `shard = "full"` over TCP (worker processes) equals `shard = "none"`
/// at world 2 and 4: the loss and gradient norm of every step, and the
/// final parameters within the DDP bound; and TCP equals threads at world
/// 2, bit for bit (both sum in rank order). Both modes recompute the
/// blocks (shard = full requires it). Five jobs, about 20 s on 2 cores.
#[test]
fn tcp_shard_full_equals_none_at_world_two_and_four() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let job = |name: &str, ranks: Ranks, shard: &str, world: usize| {
        TinyJob::new(&data, &tmp.path().join(name), ranks).batch(1).shard(shard).set(&[
            "optimizer.lr=2e-4",
            "objective.recompute=\"blocks\"",
            &format!("data.streams={world}"),
        ])
    };
    for world in [2, 4] {
        let none = job(&format!("none-{world}"), Ranks::Processes(world), "none", world).run();
        let full = job(&format!("full-{world}"), Ranks::Processes(world), "full", world).run();
        let log0 = std::fs::read_to_string(full.join("logs/rank-0.log")).unwrap();
        assert!(
            log0.contains(&format!("world {world} (tcp)")),
            "rank 0 did not train at world {world} over TCP:\n{log0}"
        );
        let (a, b) = (step_log(&none), step_log(&full));
        assert_eq!((a.len(), b.len()), (5, 5), "world {world}: one metrics line per step");
        for (x, y) in a.iter().zip(&b) {
            assert!(
                (x.total - y.total).abs() <= LOSS_RTOL * x.total.abs(),
                "world {world}, step {}: loss {} (none) vs {} (full)",
                x.step,
                x.total,
                y.total
            );
            assert!(
                (x.grad_norm - y.grad_norm).abs() <= GRAD_NORM_RTOL * x.grad_norm.abs(),
                "world {world}, step {}: grad norm {} (none) vs {} (full)",
                x.step,
                x.grad_norm,
                y.grad_norm
            );
        }
        let (d, at) = max_abs_diff(&final_weights(&none), &final_weights(&full));
        eprintln!("TCP world {world}: max |Δparam| shard full vs none {d:e} ({at})");
        assert!(d <= PARAM_TOL, "TCP world {world}: shard full vs none: max |Δ| {d:e} in {at}");
        let st = nf_worker::checkpoint::read_train_state(&latest_checkpoint(&full)).unwrap();
        assert_eq!((st.step, st.world, st.shard), (5, world, nf_worker::parallel::ShardMode::Full));
        if world == 2 {
            let threads = job("threads-full", Ranks::Threads(2), "full", 2).run();
            assert_bitwise_equal(
                "world 2, shard full: TCP vs threads",
                &final_weights(&full),
                &final_weights(&threads),
            );
        }
    }
}
