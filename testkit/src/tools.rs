//! External tools on PATH: the ones a test cannot do without
//! ([`require_tool`]: promtool, prometheus, python3, yamllint) and linters
//! it skips where they are missing, unless `NF_REQUIRE_TOOLS` is set
//! ([`missing_tool`]; scripts/test.sh installs them all and sets it, so CI
//! cannot pass without running them).

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Stdio};

/// An external tool on PATH, if any.
pub fn find_tool(name: &str) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join(name)).find(|p| p.is_file())
}

/// An external tool on PATH, or a panic that says how to install it.
pub fn require_tool(name: &str, install: &str) -> PathBuf {
    find_tool(name).unwrap_or_else(|| panic!("`{name}` is not on PATH: install it ({install}); scripts/test.sh does"))
}

/// A linter that is missing: skipped with a note on a developer machine,
/// a failure where `NF_REQUIRE_TOOLS` is set.
pub fn missing_tool(what: &str) {
    if std::env::var_os("NF_REQUIRE_TOOLS").is_some() {
        panic!("{what} is required (NF_REQUIRE_TOOLS is set) but not installed");
    }
    eprintln!("SKIPPED: {what} is not installed");
}

/// `promtool check metrics` on an exposition text (stdin): whether it
/// exited 0, and what it printed (stdout, then stderr).
pub fn promtool_check(text: &str) -> (bool, String) {
    let promtool = require_tool("promtool", "apt-get install prometheus");
    let mut child = Command::new(promtool)
        .args(["check", "metrics"])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawning promtool");
    child.stdin.take().unwrap().write_all(text.as_bytes()).unwrap();
    let out = child.wait_with_output().unwrap();
    let msg = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), msg)
}

/// [`promtool_check`] with nothing to say: Err(its output) on a failure or
/// any lint message.
pub fn promtool_check_metrics(text: &str) -> Result<(), String> {
    match promtool_check(text) {
        (true, msg) if msg.trim().is_empty() => Ok(()),
        (ok, msg) => {
            Err(format!("promtool check metrics: {}\n{msg}", if ok { "exit 0 with output" } else { "failed" }))
        }
    }
}
