//! With feature `cuda`: compiles `kernels/*.cu` (with `kernels/common.cuh`) to PTX with nvcc (found as
//! `$NVCC`, on `PATH`, or under `$CUDA_HOME/bin`) for `CUDA_COMPUTE_CAP`
//! (default 90, H100/H200); the PTX is embedded and JIT-loaded by the driver.
//! `flash_wgmma.cu` (Hopper's warpgroup MMA) is compiled for sm_90a whatever
//! the capability: its PTX loads only on sm_90 cards, and only when
//! `kernels.flash_wgmma` asks for it.
//! Without the feature nothing is built, so CPU builds need no CUDA toolchain.

use std::path::PathBuf;
use std::process::Command;

const KERNELS: &[&str] = &["flash_attn", "flash_wgmma", "fused", "optim", "rng"];

/// Kernels that use sm_90a's arch-specific instructions (wgmma).
const SM90A: &[&str] = &["flash_wgmma"];

/// Kernels compiled without `--use_fast_math`: the generator's normals must
/// match the host's to a few ulps (accurate `logf` / `sincosf`).
const ACCURATE: &[&str] = &["rng"];

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    for k in KERNELS {
        println!("cargo:rerun-if-changed=kernels/{k}.cu");
    }
    // included by fused.cu and optim.cu, and by flash_attn.cu
    println!("cargo:rerun-if-changed=kernels/common.cuh");
    // included by flash_attn.cu and flash_wgmma.cu
    for h in ["flash_common", "flash_fwd", "flash_bwd", "flash_wgmma"] {
        println!("cargo:rerun-if-changed=kernels/{h}.cuh");
    }
    println!("cargo:rerun-if-changed=kernels_digest.rs");
    println!("cargo:rerun-if-env-changed=CUDA_COMPUTE_CAP");
    println!("cargo:rerun-if-env-changed=NVCC");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        println!("cargo:rustc-env=NF_KERNELS_DIGEST=none");
        return;
    }
    println!("cargo:rustc-env=NF_KERNELS_DIGEST={}", kernels_digest());
    let out = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    let nvcc = std::env::var("NVCC")
        .ok()
        .or_else(|| std::env::var("CUDA_HOME").ok().map(|h| format!("{h}/bin/nvcc")))
        .unwrap_or_else(|| "nvcc".into());
    let cap = std::env::var("CUDA_COMPUTE_CAP").unwrap_or_else(|_| "90".into());
    let cap = cap.trim_end_matches('a');
    for k in KERNELS {
        let src = format!("kernels/{k}.cu");
        let dst = out.join(format!("{k}.ptx"));
        let fast: &[&str] = if ACCURATE.contains(k) { &[] } else { &["--use_fast_math"] };
        let arch = if SM90A.contains(k) { "sm_90a".to_string() } else { format!("sm_{cap}") };
        let status = Command::new(&nvcc)
            .args(["-ptx", "-O3", "-std=c++17"])
            .args(fast)
            .args([&format!("-arch={arch}"), &src, "-o"])
            .arg(&dst)
            .status()
            .unwrap_or_else(|e| {
                panic!("running {nvcc} for {src}: {e} (set NVCC or CUDA_HOME; see scripts/cuda-toolchain.sh)")
            });
        assert!(status.success(), "nvcc failed on {src}");
    }
}

include!("kernels_digest.rs");
