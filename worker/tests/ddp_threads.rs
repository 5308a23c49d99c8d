//! DDP equivalence and resume equivalence of the trainer with ranks as
//! threads, on a real Parquet set (tiny preset, f32).

mod common;

use common::*;
use nf_worker::launch::run_threads;

#[test]
fn world_two_equals_world_one_with_the_same_global_batch() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 12, 6);
    let run = |name: &str, world: usize, batch: usize, shard: &str| {
        let out = tmp.path().join(name);
        // the default learning rate (2e-4): Adam turns last-bit gradient
        // differences of near-zero gradients into parameter differences ∝ lr
        let cfg = config(
            &data,
            &out,
            &[&format!("parallel.batch_size={batch}"), &format!("parallel.shard=\"{shard}\""), "optimizer.lr=2e-4"],
        );
        run_threads(&cfg, world, stop()).unwrap();
        (final_weights(&out), step_log(&out))
    };
    let (one, log1) = run("w1", 1, 2, "none");
    let (two, log2) = run("w2", 2, 1, "none");
    let (two_sharded, log2s) = run("w2s", 2, 1, "optimizer");
    // Adam is nearly invariant to the gradient's scale, so the parameters
    // alone would hide an averaging bug: the losses and the gradient norm
    // of every step must agree too.
    for ((a, b), c) in log1.iter().zip(&log2).zip(&log2s) {
        for (key, x, y, z) in
            [("total", a.total, b.total, c.total), ("grad_norm", a.grad_norm, b.grad_norm, c.grad_norm)]
        {
            assert!((x - y).abs() <= 1e-5 * x.abs(), "step {}: {key} {x} (world 1) vs {y} (world 2)", a.step);
            assert_eq!(y, z, "step {}: {key} differs between shard none and optimizer", a.step);
        }
    }
    assert_eq!(log1.len(), 5);
    let (d, _) = max_abs_diff(&one, &two);
    let (ds, _) = max_abs_diff(&one, &two_sharded);
    let (dn, _) = max_abs_diff(&two, &two_sharded);
    eprintln!("worst: {:?}", worst_tensors(&one, &two, 6));
    eprintln!("max |Δ| world1 vs world2: {d:e}; vs world2 sharded: {ds:e}; world2 none vs sharded: {dn:e}");
    assert!(d < 1e-5, "world 1 vs world 2: {d}");
    assert!(ds < 1e-5, "world 1 vs world 2 shard=optimizer: {ds}");
    assert_eq!(dn, 0.0, "shard none and optimizer must give identical parameters");
    // and training did something
    let init =
        nf_model::WanModel::init(&nf_model::ModelConfig::tiny(), 0, candle_core::DType::F32, &candle_core::Device::Cpu)
            .unwrap()
            .params
            .tensors();
    assert!(max_abs_diff(&init, &one).0 > 1e-4);
}

#[test]
fn resume_after_five_steps_equals_ten_straight() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 10, 6);
    let straight = tmp.path().join("straight");
    let cfg = config(&data, &straight, &["job.steps=10", "parallel.shard=\"optimizer\""]);
    run_threads(&cfg, 2, stop()).unwrap();
    let resumed = tmp.path().join("resumed");
    let cfg5 = config(&data, &resumed, &["job.steps=5", "parallel.shard=\"optimizer\""]);
    run_threads(&cfg5, 2, stop()).unwrap();
    let cfg10 = config(&data, &resumed, &["job.steps=10", "parallel.shard=\"optimizer\""]);
    run_threads(&cfg10, 2, stop()).unwrap();
    let (a, b) = (final_weights(&straight), final_weights(&resumed));
    assert_eq!(max_abs_diff(&a, &b).0, 0.0, "resumed parameters must equal the straight run bit for bit");
    // optimizer state too
    let ls = nf_worker::checkpoint::latest(&straight.join("checkpoints")).unwrap();
    let lr = nf_worker::checkpoint::latest(&resumed.join("checkpoints")).unwrap();
    for f in ["optimizer-00000-of-00002.safetensors", "optimizer-00001-of-00002.safetensors"] {
        let (x, _) = nf_worker::checkpoint::read_tensors(&ls.join(f)).unwrap();
        let (y, _) = nf_worker::checkpoint::read_tensors(&lr.join(f)).unwrap();
        for k in ["master", "exp_avg", "exp_avg_sq"] {
            let d = (&x[k] - &y[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(d, 0.0, "{f}:{k}");
        }
    }
    // data order: same cursor
    let sa = nf_worker::checkpoint::read_train_state(&ls).unwrap();
    let sb = nf_worker::checkpoint::read_train_state(&lr).unwrap();
    assert_eq!(sa.data_cursor, sb.data_cursor);
    assert_eq!((sa.step, sb.step), (10, 10));
}

#[test]
fn recomputing_block_activations_trains_the_same_parameters() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 12, 6);
    let run = |name: &str, recompute: &str| {
        let out = tmp.path().join(name);
        let cfg = config(&data, &out, &[&format!("objective.recompute=\"{recompute}\""), "optimizer.lr=2e-4"]);
        run_threads(&cfg, 2, stop()).unwrap();
        (final_weights(&out), step_log(&out))
    };
    let ((stored, log_s), (recomputed, log_r)) = (run("stored", "none"), run("recomputed", "blocks"));
    for (a, b) in log_s.iter().zip(&log_r) {
        for (key, x, y) in [("total", a.total, b.total), ("grad_norm", a.grad_norm, b.grad_norm)] {
            assert!((x - y).abs() <= 1e-5 * x.abs(), "step {}: {key} {x} (stored) vs {y} (recomputed)", a.step);
        }
    }
    assert_eq!(log_s.len(), 5);
    let (d, _) = max_abs_diff(&stored, &recomputed);
    assert!(d < 1e-5, "stored vs recomputed activations: max |Δ parameter| = {d}");
}

#[test]
fn bf16_parameters_sharded_checkpoint_the_same_f32_master_as_unsharded() {
    // bf16 parameters keep their f32 master: with shard = "optimizer" only
    // the primary holds the joined copy that model.safetensors is written from
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 8, 6);
    let run = |name: &str, shard: &str| {
        let out = tmp.path().join(name);
        let cfg = config(&data, &out, &["job.steps=3", "job.dtype=\"bf16\"", &format!("parallel.shard=\"{shard}\"")]);
        run_threads(&cfg, 2, stop()).unwrap();
        final_weights(&out)
    };
    let (none, sharded) = (run("none", "none"), run("sharded", "optimizer"));
    assert_eq!(max_abs_diff(&none, &sharded).0, 0.0, "the sharded run's checkpoint differs from the unsharded one");
    // the f32 master, not the bf16 parameters, went into the checkpoint
    let off_bf16 = sharded.values().any(|t| {
        let r = t.to_dtype(candle_core::DType::BF16).unwrap().to_dtype(candle_core::DType::F32).unwrap();
        (t - r).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() > 0.0
    });
    assert!(off_bf16, "every checkpointed value is a bf16 value: the master was not written");
}
