//! The CUDA kernels on the CPU: model/kernels/sim/warpsim.h runs every
//! thread of a block as a fiber, with ldmatrix, mma.sync, cp.async, the
//! warp collectives and (for 128-thread warpgroups) wgmma simulated to the
//! PTX ISA's layouts, and a scheduler that lets one warp run ahead to its
//! next barrier. Its harnesses hold flash_attn.cu's kernels (the 64-query
//! tiles that GPUs have run, the 128-query `_mt2` ones) and flash_wgmma.cu's
//! forward and backward (which no GPU has run yet) against an f64
//! attention, forward and backward, and optim.cu's multi-tensor AdamW against its per-part kernel
//! bit for bit. A harness is C++, built here with the host's `c++`
//! (scripts/test.sh installs g++ where it is missing).
//!
//! The simulator must be able to fail: six known bugs planted in a copy of
//! the kernels (a missing `__syncthreads` before a shared buffer is refilled,
//! the wrong row tile's A fragment in an MMA, a missing one before the
//! atomic dQ reads dS, wgmma's scores read before its wait, a
//! transposed operand read as K-major, and a key's mask range one tag too
//! wide) must each
//! make the flash harness report failures in the kernels they reach, and
//! only there.

use std::path::{Path, PathBuf};
use std::process::Command;

fn kernels_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels")
}

/// `c++ -O2 ... harness.cpp -o out`, with the simulator's include directory
/// from `kernels` (the real one or a planted copy).
fn build(kernels: &Path, harness: &str, out: &Path) {
    let sim = kernels.join("sim");
    let status = Command::new("c++")
        .args(["-std=c++17", "-O2", "-U_FORTIFY_SOURCE", "-ffp-contract=off", "-fno-strict-aliasing", "-w"])
        .arg("-I")
        .arg(&sim)
        .arg(sim.join(harness))
        .arg("-o")
        .arg(out)
        .status()
        .unwrap_or_else(|e| panic!("running `c++` (install g++; scripts/test.sh does): {e}"));
    assert!(status.success(), "building {harness} for the warp simulator failed");
}

/// `harness` built from `kernels` into `bin` and run with `args`: whether it
/// exited 0, and what it printed.
fn build_and_run(kernels: &Path, harness: &str, bin: &Path, args: &[&str]) -> (bool, String) {
    build(kernels, harness, bin);
    let out = Command::new(bin).args(args).output().expect("running a warp-simulator harness");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

fn tmp(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("kernel_sim");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn rows(text: &str, kind: &str) -> usize {
    text.lines().filter(|l| l.starts_with(kind)).count()
}

#[test]
fn flash_kernels_match_f64_attention_in_the_warp_simulator() {
    let (ok, text) = build_and_run(&kernels_dir(), "flash_sim.cpp", &tmp("flash_sim"), &[]);
    println!("{text}");
    assert!(ok, "flash kernels disagree with the f64 reference in the simulator:\n{text}");
    assert_eq!(rows(&text, "FAIL"), 0);
    // every kernel at every head width, both scheduling modes
    for kernel in [
        "fwd_d",
        "fwd split 2_d",
        "fwd_mt2_d",
        "fwd_wg_d",
        "fwd_wg split 2_d",
        "bwd_wg_d",
        "bwd_dq_wg_d",
        "bwd atomic_d",
        "bwd (no dQ)_d",
        "bwd_dq_d",
        "bwd_dq_mt2_d",
    ] {
        for d in [64, 128] {
            for late in ["", " late"] {
                let name = format!("{kernel}{d}{late} ");
                assert!(text.lines().any(|l| l.starts_with("ok") && l.contains(&name)), "no ok row for {name:?}");
            }
        }
    }
    assert!(text.contains("fwd_mt2k32_d128 late"), "the 32-key D = 128 forward did not run");
    for name in ["fwd_k32_d128 late ", "fwd_k32 split 2_d128 ", "bwd_dq_k32_d128 late "] {
        assert!(
            text.lines().any(|l| l.starts_with("ok") && l.contains(name)),
            "no ok row for {name:?} (kernels.flash_k32)"
        );
    }
    // the element mask's tag ranges against the rule, every pair of tags
    assert!(text.lines().any(|l| l.starts_with("ok mask ranges: 14824 pairs")), "no mask-range row:\n{text}");
    // and 5 cases at Dh 64 and 128, 1 at 16 and 32, each in both modes (the
    // wgmma kernels at 64 and 128 only)
    assert_eq!(rows(&text, "ok "), 547, "the harness's cases give 547 rows:\n{text}");
}

#[test]
fn multi_tensor_adamw_matches_the_per_part_kernel_in_the_warp_simulator() {
    let (ok, text) = build_and_run(&kernels_dir(), "optim_sim.cpp", &tmp("optim_sim"), &[]);
    println!("{text}");
    assert!(ok, "the multi-tensor AdamW disagrees with the per-part kernel in the simulator:\n{text}");
    assert_eq!(rows(&text, "ok "), 16, "every case in both scheduling modes:\n{text}");
}

/// A copy of model/kernels with `old` replaced by `new` in `file`.
fn planted(name: &str, file: &str, old: &str, new: &str) -> PathBuf {
    let dir = tmp(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("sim")).unwrap();
    for sub in ["", "sim"] {
        for e in std::fs::read_dir(kernels_dir().join(sub)).unwrap() {
            let p = e.unwrap().path();
            if p.is_file() {
                std::fs::copy(&p, dir.join(sub).join(p.file_name().unwrap())).unwrap();
            }
        }
    }
    let path = dir.join(file);
    let src = std::fs::read_to_string(&path).unwrap();
    assert_eq!(src.matches(old).count(), 1, "the planted bug's anchor in {file} must occur once: {old:?}");
    std::fs::write(&path, src.replacen(old, new, 1)).unwrap();
    dir
}

#[test]
fn the_warp_simulator_catches_planted_kernel_bugs() {
    let bugs = [
        // the forward refills a K/V buffer another warp may still read: every
        // forward fails (64- and 128-query tiles), no backward kernel
        (
            "missing_barrier",
            "flash_fwd.cuh",
            "    mma_pb<D, MT, NT, LD>(o, s, cV, lane);\n    __syncthreads();",
            "    mma_pb<D, MT, NT, LD>(o, s, cV, lane);\n",
            &["fwd_d", "fwd_mt2_d"][..],
            "bwd",
        ),
        // Q·Kᵀ feeds the first row tile's A fragment to the second's MMA: only
        // the kernels with two row tiles a warp fail
        (
            "wrong_row_tile",
            "flash_common.cuh",
            "mma16816(acc[m][2 * jj], a[m], bb[0], bb[1]);",
            "mma16816(acc[m][2 * jj], a[0], bb[0], bb[1]);",
            &["fwd_mt2_d", "bwd_dq_mt2_d"][..],
            "fwd_d64 ",
        ),
        // the key-tile backward's atomic dQ reads dS before every warp has
        // written its part: its dQ fails, the deterministic dQ kernel does not
        (
            "atomic_dq_barrier",
            "flash_bwd.cuh",
            "    if (dQ != nullptr) {\n      __syncthreads();",
            "    if (dQ != nullptr) {",
            &["bwd atomic_d64", "bwd atomic_d128"][..],
            "bwd_dq_d64 ",
        ),
        // the wgmma forward reads S before waiting for its MMAs: it fails
        // where they complete only at the wait (late), nothing else does
        (
            "wgmma_wait",
            "flash_wgmma.cu",
            "    wg_commit();\n    wg_wait<0>();\n    wg_hold(s[0]);\n    fwd_softmax",
            "    wg_commit();\n    wg_hold(s[0]);\n    fwd_softmax",
            &["fwd_wg_d64 late", "fwd_wg_d128 late"][..],
            "fwd_d64 ",
        ),
        // the wgmma dK/dV kernel's dV reads dO (MN-major, transposed) as if
        // K-major: its dV fails at D = 64 (at 128 the misread runs past the
        // launch's shared memory and the simulator stops there), the wgmma
        // dQ kernel does not
        (
            "wgmma_layout",
            "flash_wgmma.cu",
            "wgmma_rs_t<D>(dv, pa[kq], desc_mn<D>(cdO, kq), 1);",
            "wgmma_rs_t<D>(dv, pa[kq], desc_k<D>(cdO, kq), 1);",
            &["bwd_wg_d64", "bwd_wg_d64 late"][..],
            "bwd_dq_wg_d64 ",
        ),
        // a noisy key's column range admits the clean query of its own block:
        // the exhaustive mask check and the key-tile backward fail, the
        // forward (row ranges) does not
        (
            "noisy_key_range",
            "flash_common.cuh",
            "if (kt & 1) return {kt, kt, -2};",
            "if (kt & 1) return {kt - 1, kt, -2};",
            &["mask ranges", "bwd atomic_d16"][..],
            "fwd_d64 ",
        ),
    ];
    for (name, file, old, new, must_fail, spared) in bugs {
        let dir = planted(name, file, old, new);
        let (ok, text) = build_and_run(&dir, "flash_sim.cpp", &dir.join("flash_sim"), &["--quick"]);
        assert!(!ok, "{name}: the planted bug went unnoticed:\n{text}");
        let fails: Vec<&str> = text.lines().filter(|l| l.starts_with("FAIL ")).collect();
        for k in must_fail {
            assert!(fails.iter().any(|l| l.contains(k)), "{name}: no failing row of {k}:\n{text}");
        }
        // rows of kernels the bug cannot reach still pass
        let spared_ok = text.lines().filter(|l| l.starts_with("ok ") && l.contains(spared)).count();
        assert!(
            spared_ok > 0 && fails.iter().all(|l| !l.contains(spared)),
            "{name}: {spared:?} rows failed too:\n{text}"
        );
    }
}
