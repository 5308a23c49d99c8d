//! What every `worker` subcommand shares, the lean ones of `main.rs` (train,
//! eval-loss) and the tools of [`crate::tools::cli`]: the `--config` /
//! `--set` arguments ([`ConfigArgs`]) and a command's outcome ([`Done`] or
//! [`Failed`]), which `main` turns into output and an exit code in one place.

use std::path::PathBuf;
use std::process::ExitCode;

use crate::exit::Exit;

/// The run config of a command: a TOML file and `--set` overrides.
#[derive(clap::Args, Clone)]
pub struct ConfigArgs {
    /// Run config (TOML).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config field: `--set job.steps=10` (TOML value syntax).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

/// A command that failed: the message `main` prints (after the command's
/// name) and the exit code it returns — the one place errors become codes.
pub struct Failed {
    pub cmd: &'static str,
    pub msg: String,
    pub exit: Exit,
}

impl Failed {
    pub fn new(cmd: &'static str, exit: Exit) -> impl FnOnce(String) -> Self {
        move |msg| Self { cmd, msg, exit }
    }
}

/// What a command's `Ok` prints, then its exit code.
pub enum Done {
    Quiet(ExitCode),
    Print(String),
}
