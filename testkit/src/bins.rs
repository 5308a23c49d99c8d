//! The repository and the workspace binaries.
//!
//! `worker` and `coordinator` belong to packages other than most of the
//! tests that run them, so `CARGO_BIN_EXE_*` does not name them. [`bin`]
//! builds them once per test process with the cargo that built this crate
//! (`cargo build --bins -p nf-worker -p nf-coordinator`, same profile and
//! target directory: a no-op after `cargo nextest run --workspace`, which
//! has built them already) and takes them from `target/<profile>/`, the
//! parent of the test executable's `deps/` directory. `NF_TEST_BIN_DIR`
//! names a directory of prebuilt binaries instead (no build; scripts/test.sh
//! sets it, because that build's default features differ from the test
//! build's and would rebuild candle).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("testkit/ has a parent").to_path_buf()
}

/// A path under the repository root.
pub fn repo(rel: &str) -> PathBuf {
    repo_root().join(rel)
}

/// `target/<profile>/`: the directory above the test executable's `deps/`.
fn profile_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("current_exe");
    let deps = exe.parent().expect("test executable has a directory");
    deps.parent().expect("deps/ has a parent").to_path_buf()
}

/// Builds the binaries as the module doc says; the directory they are in.
fn build() -> Result<PathBuf, String> {
    let dir = profile_dir();
    let profile = dir.file_name().and_then(|n| n.to_str()).unwrap_or("debug").to_string();
    let mut cmd = Command::new(env!("CARGO"));
    cmd.current_dir(repo_root()).args(["build", "--bins", "-p", "nf-worker", "-p", "nf-coordinator"]);
    match profile.as_str() {
        "debug" => {}
        "release" => {
            cmd.arg("--release");
        }
        other => {
            cmd.args(["--profile", other]);
        }
    }
    // the same target directory as the test executable
    if let Some(target) = dir.parent() {
        cmd.env("CARGO_TARGET_DIR", target);
    }
    let out = cmd.output().map_err(|e| format!("running {cmd:?}: {e}"))?;
    if !out.status.success() {
        return Err(format!("{cmd:?} failed:\n{}", String::from_utf8_lossy(&out.stderr)));
    }
    Ok(dir)
}

/// The path of workspace binary `name` (`worker`, `coordinator`), built if needed.
pub fn bin(name: &str) -> PathBuf {
    static DIR: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    let dir = DIR.get_or_init(|| match std::env::var_os("NF_TEST_BIN_DIR") {
        Some(d) => Ok(PathBuf::from(d)),
        None => build(),
    });
    let dir = dir.as_ref().unwrap_or_else(|e| panic!("building the workspace binaries: {e}"));
    let p = dir.join(name);
    assert!(p.is_file(), "{} is missing (NF_TEST_BIN_DIR or the cargo build above should provide it)", p.display());
    p
}
