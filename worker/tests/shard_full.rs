//! `parallel.shard = "full"` (ZeRO-3) with ranks as threads, on a real
//! Parquet set (tiny preset, f32): the same training as `shard = "none"`
//! at world 2 and 4, a rank's parameter and optimizer memory 1/world of
//! the unsharded rank's, bit-exact resume, resharding into `none`, the
//! inline gatherer (NCCL's path) equal to the communication thread, and the
//! config rule. tests/tests/ddp_tcp.rs runs the TCP side.

mod common;

use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::Duration;

use candle_core::Device;
use common::*;
use nf_worker::collective::threads::ThreadGroup;
use nf_worker::launch::run_threads;
use nf_worker::parallel::{Parallelism, ShardMode};
use nf_worker::{Trainer, WorkerContext};

/// Parameters after 5 steps, shard full vs none (the DDP tests' bound).
const PARAM_TOL: f64 = 1e-5;
/// Relative, per step: the loss is computed from the same parameters.
const LOSS_RTOL: f64 = 1e-6;
/// Relative, per step: the squared norm is summed per unit chunk instead
/// of per bucket chunk (the DDP tests' bound).
const GRAD_NORM_RTOL: f64 = 5e-5;

/// A tiny run at world `world` (one sample per rank, `world` streams).
fn sets(world: usize, shard: &str, recompute: &str) -> Vec<String> {
    vec![
        "parallel.batch_size=1".into(),
        format!("data.streams={world}"),
        format!("parallel.shard=\"{shard}\""),
        format!("objective.recompute=\"{recompute}\""),
        "optimizer.lr=2e-4".into(),
    ]
}

fn cfg_for(data: &std::path::Path, out: &std::path::Path, extra: &[String]) -> nf_worker::RunConfig {
    config(data, out, &extra.iter().map(String::as_str).collect::<Vec<_>>())
}

#[test]
fn shard_full_equals_none_on_threads_at_world_two_and_four() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 12, 6);
    for world in [2, 4] {
        let run = |name: &str, shard: &str, recompute: &str| {
            let out = tmp.path().join(format!("{name}-w{world}"));
            run_threads(&cfg_for(&data, &out, &sets(world, shard, recompute)), world, stop()).unwrap();
            out
        };
        // the reference recomputes too (recompute vs stored: ddp_threads.rs)
        let (none, stored, full) =
            (run("none", "none", "blocks"), run("stored", "none", "none"), run("full", "full", "blocks"));
        let (ln, lf) = (step_log(&none), step_log(&full));
        assert_eq!((ln.len(), lf.len()), (5, 5), "world {world}: five steps each");
        for (a, b) in ln.iter().zip(&lf) {
            let rel = |x: f64, y: f64| (x - y).abs() / x.abs().max(1e-30);
            assert!(
                rel(a.total, b.total) <= LOSS_RTOL,
                "world {world}, step {}: loss {} vs {}",
                a.step,
                a.total,
                b.total
            );
            assert!(
                rel(a.grad_norm, b.grad_norm) <= GRAD_NORM_RTOL,
                "world {world}, step {}: grad norm {} (none) vs {} (full)",
                a.step,
                a.grad_norm,
                b.grad_norm
            );
        }
        let (wn, ws, wf) = (final_weights(&none), final_weights(&stored), final_weights(&full));
        assert_eq!(wf.len(), wn.len(), "model.safetensors of a full run holds every tensor");
        let (d, at) = max_abs_diff(&wn, &wf);
        let (ds, ats) = max_abs_diff(&ws, &wf);
        eprintln!(
            "world {world}: max |Δparam| full vs none {d:e} ({at}); vs none with stored activations {ds:e} ({ats})"
        );
        assert!(d <= PARAM_TOL, "world {world}: shard full vs none: max |Δ| {d:e} in {at}");
        assert!(ds <= PARAM_TOL, "world {world}: shard full vs none (stored activations): max |Δ| {ds:e} in {ats}");
        // and the runs trained: the parameters moved from their init
        let init = nf_model::WanModel::init(&nf_model::ModelConfig::tiny(), 0, candle_core::DType::F32, &Device::Cpu)
            .unwrap()
            .params
            .tensors();
        assert!(max_abs_diff(&init, &wf).0 > 1e-4, "world {world}: the full run did not train");
        // each rank wrote its optimizer chunks
        let st = nf_worker::checkpoint::read_train_state(&latest_checkpoint(&full)).unwrap();
        assert_eq!((st.shard, st.world), (ShardMode::Full, world));
        for r in 0..world {
            let f = latest_checkpoint(&full).join(nf_worker::checkpoint::optimizer_file(r, world));
            assert!(f.is_file(), "{} missing", f.display());
        }
    }
}

/// Bytes a rank holds in parameters and optimizer state after two steps,
/// measured on the tensors it keeps (each storage once), for each rank of
/// a `world`-thread job.
fn held_after_two_steps(data: &std::path::Path, out: &std::path::Path, world: usize, shard: &str) -> Vec<[usize; 2]> {
    let cfg = cfg_for(data, out, &sets(world, shard, "blocks"));
    let group = ThreadGroup::new(world, Duration::from_secs(60));
    let handles: Vec<_> = (0..world)
        .map(|rank| {
            let (cfg, member) = (cfg.clone(), group.member(rank));
            std::thread::spawn(move || {
                let ctx = WorkerContext {
                    parallel: Parallelism::new(rank, world, rank, cfg.parallel.shard).unwrap(),
                    collective: Box::new(member),
                    device: Device::Cpu,
                    step_counter: Arc::new(AtomicU64::new(0)),
                    stop: stop(),
                    reporter: None,
                };
                let mut t = Trainer::new(&cfg, ctx).unwrap();
                for _ in 0..2 {
                    t.train_step().unwrap();
                }
                let h = t.held_bytes();
                [h.params, h.optimizer]
            })
        })
        .collect();
    handles.into_iter().map(|h| h.join().unwrap()).collect()
}

#[test]
fn shard_full_holds_one_world_th_of_the_parameters_and_optimizer_state() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 12, 6);
    let model =
        nf_model::WanModel::skeleton(&nf_model::ModelConfig::tiny(), candle_core::DType::F32, &Device::Cpu).unwrap();
    let (n, tensors) = (model.params.num_elements(), model.params.len());
    let none = held_after_two_steps(&data, &tmp.path().join("none"), 2, "none");
    // unsharded: every parameter (f32) and a 12-byte-a-value optimizer state
    assert!(none.iter().all(|&[p, o]| p == 4 * n && o == 12 * n), "shard none holds {none:?}, N = {n}");
    for world in [2, 4] {
        let full = held_after_two_steps(&data, &tmp.path().join(format!("full-{world}")), world, "full");
        let units = nf_worker::fsdp::Units::new(&nf_worker::flat::ParamIndex::new(&model.params));
        let shard_len = units.layout(world).shard_len();
        // padding: under `world` values per unit
        assert!(shard_len * world < n + world * units.units.len(), "shard of {shard_len} for N = {n}");
        for (rank, &[p, o]) in full.iter().enumerate() {
            eprintln!(
                "world {world}, rank {rank}: parameters {p} B (shard none: {} B), optimizer {o} B (none: {} B)",
                4 * n,
                12 * n
            );
            // the parameters a rank keeps are placeholders: one value each
            assert_eq!(p, 4 * tensors, "world {world}, rank {rank}: parameter bytes");
            assert_eq!(o, 12 * shard_len, "world {world}, rank {rank}: optimizer bytes");
            assert!((o * world) as f64 <= 12.0 * n as f64 * 1.01, "world {world}, rank {rank}: {o} B is not 1/{world}");
        }
    }
}

#[test]
fn shard_full_resume_after_five_steps_equals_ten_straight() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 10, 6);
    let with = |out: &std::path::Path, steps: u64, shard: &str| {
        let mut s = sets(2, shard, "blocks");
        s.push(format!("job.steps={steps}"));
        cfg_for(&data, out, &s)
    };
    let straight = tmp.path().join("straight");
    run_threads(&with(&straight, 10, "full"), 2, stop()).unwrap();
    let resumed = tmp.path().join("resumed");
    run_threads(&with(&resumed, 5, "full"), 2, stop()).unwrap();
    run_threads(&with(&resumed, 10, "full"), 2, stop()).unwrap();
    let (a, b) = (final_weights(&straight), final_weights(&resumed));
    assert_eq!(max_abs_diff(&a, &b).0, 0.0, "resumed parameters must equal the straight run bit for bit");
    let ls = nf_worker::checkpoint::latest(&straight.join("checkpoints")).unwrap();
    let lr = nf_worker::checkpoint::latest(&resumed.join("checkpoints")).unwrap();
    for r in 0..2 {
        let f = nf_worker::checkpoint::optimizer_file(r, 2);
        let (x, _) = nf_worker::checkpoint::read_tensors(&ls.join(&f)).unwrap();
        let (y, _) = nf_worker::checkpoint::read_tensors(&lr.join(&f)).unwrap();
        for k in ["master", "exp_avg", "exp_avg_sq"] {
            let d = (&x[k] - &y[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert_eq!(d, 0.0, "{f}:{k}");
        }
    }
    let (sa, sb) =
        (nf_worker::checkpoint::read_train_state(&ls).unwrap(), nf_worker::checkpoint::read_train_state(&lr).unwrap());
    assert_eq!(sa.data_cursor, sb.data_cursor);
    assert_eq!((sa.step, sb.step), (10, 10));

    // the same 5-step checkpoint resumed by shard = "none" (resharded: the
    // unit chunks joined) trains on as the straight full run does
    let as_none = tmp.path().join("as-none");
    run_threads(&with(&as_none, 5, "full"), 2, stop()).unwrap();
    run_threads(&with(&as_none, 10, "none"), 2, stop()).unwrap();
    let (d, at) = max_abs_diff(&a, &final_weights(&as_none));
    assert!(d <= PARAM_TOL, "full → none resume vs full straight: max |Δ| {d:e} in {at}");

    // and by shard = "full" at another world (world 1, the same global batch of 2)
    let as_w1 = tmp.path().join("as-w1");
    run_threads(&with(&as_w1, 5, "full"), 2, stop()).unwrap();
    let mut s = sets(2, "full", "blocks");
    s.extend(["job.steps=10".to_string(), "parallel.batch_size=2".to_string()]);
    run_threads(&cfg_for(&data, &as_w1, &s), 1, stop()).unwrap();
    let (d, at) = max_abs_diff(&a, &final_weights(&as_w1));
    assert!(d <= PARAM_TOL, "full world 2 → full world 1 resume vs full straight: max |Δ| {d:e} in {at}");
}

#[test]
fn shard_full_without_block_recompute_is_a_config_error_naming_the_rule() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 4, 6);
    let e = nf_worker::RunConfig::from_toml_str(
        "[model]\npreset = \"tiny\"\n",
        "test",
        &["parallel.shard=\"full\"".into(), format!("data.urls=[\"{}\"]", data.display())],
    )
    .and_then(|c| c.validate().map(|_| c))
    .unwrap_err()
    .to_string();
    assert!(e.contains("parallel.shard = \"full\"") && e.contains("objective.recompute = \"blocks\""), "{e}");
}

/// The inline gatherer (what NCCL runs, and any backend with
/// `parallel.overlap = false`: every request run at once on the trainer's
/// thread) issues the collectives the communication thread does, in the
/// same order on the same values: the same run, bit for bit.
#[test]
fn shard_full_inline_gathers_equal_the_communication_thread_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 12, 6);
    let run = |overlap: bool| {
        let out = tmp.path().join(format!("overlap-{overlap}"));
        let mut s = sets(2, "full", "blocks");
        s.push(format!("parallel.overlap={overlap}"));
        run_threads(&cfg_for(&data, &out, &s), 2, stop()).unwrap();
        out
    };
    let (thread, inline) = (run(true), run(false));
    let (lt, li) = (step_log(&thread), step_log(&inline));
    assert_eq!(lt.len(), 5);
    for (a, b) in lt.iter().zip(&li) {
        assert_eq!(
            (a.total.to_bits(), a.grad_norm.to_bits()),
            (b.total.to_bits(), b.grad_norm.to_bits()),
            "step {}",
            a.step
        );
    }
    let (d, at) = max_abs_diff(&final_weights(&thread), &final_weights(&inline));
    assert_eq!(d, 0.0, "inline vs communication thread: max |Δ| {d:e} in {at}");
    let init = nf_model::WanModel::init(&nf_model::ModelConfig::tiny(), 0, candle_core::DType::F32, &Device::Cpu)
        .unwrap()
        .params
        .tensors();
    assert!(max_abs_diff(&init, &final_weights(&inline)).0 > 1e-4, "the inline run did not train");
}

/// Gradient accumulation (each micro-batch reduce-scattered on its own, as
/// FSDP2 does) and bf16 parameters (gathered f32 master cast per use; the
/// f32 master checkpointed) train as `shard = "none"` does.
#[test]
fn shard_full_with_accumulation_or_bf16_equals_none() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    write_dataset(&data, 12, 6);
    let cases: [(&str, &[&str]); 2] =
        [("accumulate", &["parallel.accumulate=2", "data.streams=4"]), ("bf16", &["job.dtype=\"bf16\""])];
    for (case, extra) in cases {
        let run = |shard: &str| {
            let out = tmp.path().join(format!("{case}-{shard}"));
            let mut s = sets(2, shard, "blocks");
            s.extend(extra.iter().map(|x| x.to_string()));
            run_threads(&cfg_for(&data, &out, &s), 2, stop()).unwrap();
            out
        };
        let (none, full) = (run("none"), run("full"));
        for (a, b) in step_log(&none).iter().zip(&step_log(&full)) {
            assert!(
                (a.grad_norm - b.grad_norm).abs() <= GRAD_NORM_RTOL * a.grad_norm.abs(),
                "{case}, step {}: grad norm {} (none) vs {} (full)",
                a.step,
                a.grad_norm,
                b.grad_norm
            );
        }
        let (d, at) = max_abs_diff(&final_weights(&none), &final_weights(&full));
        eprintln!("{case}: max |Δparam| full vs none {d:e} ({at})");
        assert!(d <= PARAM_TOL, "{case}: shard full vs none: max |Δ| {d:e} in {at}");
    }
}
