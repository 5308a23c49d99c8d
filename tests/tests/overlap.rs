//! `parallel.overlap`: gradient buckets reduced on a communication thread
//! while the backward runs. Correct by construction (worker/src/overlap.rs):
//! the parameters, optimizer state and data cursor after a run are
//! bit-identical with and without overlap, with ranks as threads and as
//! worker processes over TCP, world 2 and 4, shard = none and shard =
//! optimizer, with gradient accumulation and with recomputed blocks (whose
//! parameters the outer graph does not see). Small buckets, so most go during the
//! backward; metrics.jsonl says how many did and what the step waited.
//! The real `coordinator` / `worker` binaries, tiny preset, f32, 5 steps.

mod common;

use common::*;

fn assert_same_run(what: &str, on: &std::path::Path, off: &std::path::Path) {
    let (a, b) = (step_log(on), step_log(off));
    assert_eq!((a.len(), b.len()), (5, 5), "{what}: step logs {a:?} / {b:?}");
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            (x.total.to_bits(), x.grad_norm.to_bits()),
            (y.total.to_bits(), y.grad_norm.to_bits()),
            "{what}, step {}: loss {} / {}, grad norm {} / {}",
            x.step,
            x.total,
            y.total,
            x.grad_norm,
            y.grad_norm
        );
        // overlap on: most buckets went during the backward, and the step
        // reports what it waited; off: none went early
        let early =
            |l: &StepLine| l.json["overlapped_buckets"].as_u64().unwrap_or_else(|| panic!("{what}: {}", l.json));
        assert!(early(x) >= 2, "{what}, step {}: {} buckets overlapped", x.step, early(x));
        assert_eq!(early(y), 0, "{what}, step {}: overlap off", y.step);
        let wait = x.json["comm_wait_seconds"].as_f64().unwrap();
        let busy = x.json["allreduce_seconds"].as_f64().unwrap();
        assert!(wait >= 0.0 && busy >= 0.0 && wait.is_finite(), "{what}: wait {wait}, busy {busy}");
    }
    assert_bit_identical(&on.join("checkpoints"), &off.join("checkpoints"), 5, &|| {
        std::fs::read_to_string(on.join("logs/rank-0.log")).unwrap_or_default()
    });
}

#[test]
fn overlapped_reduction_gives_the_same_run_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let job = |name: &str, ranks: Ranks, overlap: bool, extra: &[&str]| {
        TinyJob::new(&data, &tmp.path().join(name), ranks)
            .batch(1)
            .set(&["optimizer.lr=2e-4", "parallel.bucket_mb=0.02", &format!("parallel.overlap={overlap}")])
            .set(extra)
    };
    // threads, world 2, shard none; world 4, shard optimizer
    let on = job("threads-on", Ranks::Threads(2), true, &[]).run();
    let off = job("threads-off", Ranks::Threads(2), false, &[]).run();
    assert_same_run("threads, world 2", &on, &off);
    let on = job("threads4-on", Ranks::Threads(4), true, &["data.streams=4"]).shard("optimizer").run();
    let off = job("threads4-off", Ranks::Threads(4), false, &["data.streams=4"]).shard("optimizer").run();
    assert_same_run("threads, world 4, shard optimizer", &on, &off);

    // TCP processes, world 2, shard optimizer, 2 micro-batches, recomputed blocks
    let extra = ["parallel.accumulate=2", "data.streams=4", "objective.recompute=\"blocks\""];
    let on = job("tcp-on", Ranks::Processes(2), true, &extra).shard("optimizer").run();
    let off = job("tcp-off", Ranks::Processes(2), false, &extra).shard("optimizer").run();
    assert_same_run("TCP, world 2, shard optimizer, accumulate 2, recompute", &on, &off);
}
