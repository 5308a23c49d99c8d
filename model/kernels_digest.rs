// Included by build.rs and by the unit test that checks
// bench/kernels_digest.py computes the same digest.
/// FNV-1a (64 bits) over the name and bytes of every `kernels/*.cu` and
/// `kernels/*.cuh`, in name order: which kernel sources the embedded PTX
/// was compiled from. `bench/pack-gpu.sh` computes the same over the
/// working tree and refuses a binary whose digest differs (cargo reruns
/// this script by file times, so a build of other kernel sources into the
/// same target directory can leave older PTX that looks up to date).
fn kernels_digest_of(dir: &std::path::Path) -> String {
    let mut files: Vec<std::path::PathBuf> = std::fs::read_dir(dir)
        .expect("reading the kernels directory")
        .map(|e| e.expect("a kernels/ entry").path())
        .filter(|p| p.is_file() && matches!(p.extension().and_then(|e| e.to_str()), Some("cu" | "cuh")))
        .collect();
    files.sort();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for f in files {
        let name = f.file_name().and_then(|n| n.to_str()).expect("a UTF-8 kernel file name").to_string();
        let bytes = std::fs::read(&f).unwrap_or_else(|e| panic!("reading {}: {e}", f.display()));
        for b in name.bytes().chain([0u8]).chain(bytes) {
            h ^= b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    }
    format!("{h:016x}")
}

/// [`kernels_digest_of`] of `kernels/` (build.rs runs in the crate's directory).
#[allow(dead_code)] // the unit test includes this file for `kernels_digest_of` alone
fn kernels_digest() -> String {
    kernels_digest_of(std::path::Path::new("kernels"))
}
