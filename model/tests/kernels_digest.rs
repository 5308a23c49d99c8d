//! The kernel-source digest the CUDA build embeds (model/build.rs) and the
//! one bench/pack-gpu.sh computes over the working tree
//! (bench/kernels_digest.py) are the same function: a mismatch would make
//! the packing refuse every build, or pass a stale one. Needs `python3`.

use std::path::Path;
use std::process::Command;

include!("../kernels_digest.rs");

fn python(dir: &Path) -> String {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../bench/kernels_digest.py");
    let out = Command::new("python3").arg(script).arg(dir).output().expect("python3");
    assert!(out.status.success(), "kernels_digest.py: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap().trim().to_string()
}

#[test]
fn the_build_and_the_packing_compute_one_digest() {
    let kernels = Path::new(env!("CARGO_MANIFEST_DIR")).join("kernels");
    assert_eq!(python(&kernels), format!("nf-kernels-digest:{}", kernels_digest_of(&kernels)), "this tree's kernels");

    // a source edited by one byte, a file added, and a file that is not a kernel source
    let t = tempfile::tempdir().unwrap();
    std::fs::write(t.path().join("a.cu"), "__global__ void k() {}\n").unwrap();
    std::fs::write(t.path().join("b.cuh"), "#pragma once\n").unwrap();
    std::fs::write(t.path().join("notes.txt"), "not a kernel").unwrap();
    let d0 = kernels_digest_of(t.path());
    assert_eq!(python(t.path()), format!("nf-kernels-digest:{d0}"));
    std::fs::write(t.path().join("notes.txt"), "edited, still not a kernel").unwrap();
    assert_eq!(kernels_digest_of(t.path()), d0, "only .cu and .cuh files count");
    std::fs::write(t.path().join("a.cu"), "__global__ void k() { }\n").unwrap();
    let d1 = kernels_digest_of(t.path());
    assert_ne!(d1, d0, "an edited kernel changes the digest");
    assert_eq!(python(t.path()), format!("nf-kernels-digest:{d1}"));
}
