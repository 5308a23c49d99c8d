//! bench/summarize_ncu.py, which turns Nsight Compute's raw page into the
//! per-class tables of BENCHMARKS.md: with `--last-step` it counts the
//! profile's last step alone, so the set-up's self-check kernels and the
//! warm-up step's one-off casts (which once put 13 ms a step of casts into a
//! table) are left out. Needs `python3` (no packages).

use std::path::Path;
use std::process::Command;

fn script(raw: &Path, args: &[&str]) -> (bool, String) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../bench/summarize_ncu.py");
    let out = Command::new("python3").arg(path).arg(raw).args(args).output().expect("python3");
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

/// A raw page in ncu's CSV layout (header, units row, one row a kernel; ms).
fn raw(dir: &Path, kernels: &[(&str, f64)]) -> std::path::PathBuf {
    let mut s =
        String::from("\"ID\",\"Kernel Name\",\"Grid Size\",\"gpu__time_duration.sum\"\n\"\",\"\",\"\",\"ms\"\n");
    for (i, (k, ms)) in kernels.iter().enumerate() {
        s.push_str(&format!("\"{i}\",\"{k}(float*)\",\"(1, 1, 1)\",\"{ms}\"\n"));
    }
    let p = dir.join("raw.csv");
    std::fs::write(&p, s).unwrap();
    p
}

#[test]
fn last_step_counts_only_the_kernels_of_the_last_step() {
    let t = tempfile::tempdir().unwrap();
    let p = raw(
        t.path(),
        &[
            ("nf_adamw_multi_w_bf16g_bf16", 0.5), // the set-up's self-check
            ("cast_bf16_f32", 40.0),              // the warm-up step's one-off casts
            ("nf_flash_fwd_d128", 10.0),
            ("nf_adamw_multi_w_bf16g_bf16", 30.0), // the warm-up step's optimizer
            ("nf_flash_fwd_d128", 11.0),
            ("cast_bf16_f32", 1.0),
            ("nf_adamw_multi_w_bf16g_bf16", 31.0), // the timed step's optimizer
        ],
    );
    let (ok, out) = script(&p, &["--last-step", "nf_adamw_multi_w"]);
    assert!(ok, "{out}");
    assert!(out.starts_with("3 kernels, 43.00 ms of GPU time"), "the last step is 11 + 1 + 31 ms: {out}");
    assert!(out.contains("| cast_bf16_f32 | 1.000 |"), "only the timed step's cast: {out}");
    let (ok, all) = script(&p, &[]);
    assert!(ok && all.starts_with("7 kernels, 123.50 ms"), "without it, every kernel: {all}");
    let (ok, err) = script(&p, &["--last-step", "no_such_kernel"]);
    assert!(!ok && err.contains("0 kernel(s) match --last-step"), "a regex that matches no step is an error: {err}");
}
