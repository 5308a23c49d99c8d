//! bench/study_rate.py, which decides in bench/study-gpu.sh whether one more
//! arm sharing the GPU raised the study's throughput: run on real
//! `metrics.jsonl` files in the trainer's format, it takes each arm's
//! median step time over the window only, leaves out the pretraining and
//! arms with too few steps, and turns each arm's slow-down into the gain of
//! N arms over N - 1. Needs `python3` (no packages).

use std::fmt::Write as _;
use std::path::Path;
use std::process::Command;

/// A metrics.jsonl of `n` steps at `unix0 + i`, step time `secs(i)`.
fn metrics(dir: &Path, unix0: f64, n: usize, secs: impl Fn(usize) -> f64) {
    std::fs::create_dir_all(dir).unwrap();
    let mut s = String::new();
    for i in 0..n {
        let line = serde_json::json!({"step": i + 1, "step_seconds": secs(i), "unix": unix0 + i as f64});
        writeln!(s, "{line}").unwrap();
    }
    // a line still being written when the script reads the file
    s.push_str("{\"step\": ");
    std::fs::write(dir.join("metrics.jsonl"), s).unwrap();
}

fn script(args: &[&str]) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../bench/study_rate.py");
    let out = Command::new("python3").arg(path).args(args).output().expect("python3");
    assert!(out.status.success(), "study_rate.py {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn each_arm_is_compared_with_itself_over_the_window() {
    let t = tempfile::tempdir().unwrap();
    let root = t.path();
    let (a, b) = (root.join("fps50/baseline/seed0"), root.join("fps50/next-forcing-3/seed0"));
    // window A (unix 1000..): baseline 0.1 s a step, MCP 0.2; steps before
    // the window at 9 s must not count
    metrics(&a, 900.0, 150, |i| if i < 100 { 9.0 } else { 0.1 });
    metrics(&b, 900.0, 150, |i| if i < 100 { 9.0 } else { 0.2 });
    // the pretraining and an arm that only just started are left out
    metrics(&root.join("pretrain/run"), 1000.0, 50, |_| 5.0);
    metrics(&root.join("fps50/baseline/seed1"), 1040.0, 5, |_| 5.0);
    let wa = script(&["medians", root.to_str().unwrap(), "1000"]);
    let ma: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&wa).unwrap();
    assert_eq!(ma.len(), 2, "two arms in window A: {wa}");
    let by = |m: &serde_json::Map<String, serde_json::Value>, d: &Path| {
        m[&d.join("metrics.jsonl").display().to_string()].as_f64().unwrap()
    };
    assert!((by(&ma, &a) - 0.1).abs() < 1e-12 && (by(&ma, &b) - 0.2).abs() < 1e-12, "{wa}");

    // window B, with a third arm beside them: each of the two 1.25x slower,
    // so three arms do 3/2 / 1.25 = 1.2 times the work of two
    metrics(&a, 2000.0, 60, |_| 0.125);
    metrics(&b, 2000.0, 60, |_| 0.25);
    metrics(&root.join("fps50/next-forcing-1/seed0"), 2000.0, 60, |_| 0.15);
    let wb = script(&["medians", root.to_str().unwrap(), "2000"]);
    let (fa, fb) = (root.join("a.json"), root.join("b.json"));
    std::fs::write(&fa, &wa).unwrap();
    std::fs::write(&fb, &wb).unwrap();
    let g = script(&["gain", fa.to_str().unwrap(), fb.to_str().unwrap(), "3"]);
    let v: Vec<&str> = g.split_whitespace().collect();
    assert_eq!(v, ["1.200", "2"], "gain and shared arms: {g}");

    // no arm in both windows: no evidence of a gain
    std::fs::write(&fb, "{}").unwrap();
    assert_eq!(script(&["gain", fa.to_str().unwrap(), fb.to_str().unwrap(), "3"]).trim(), "0.000 0");
}
