//! The harness every integration test of the workspace shares
//! (coordinator/tests, worker/tests, tests/tests): the real `worker` and
//! `coordinator` binaries as child processes with their output captured,
//! the ports those children listen on, the external tools (promtool,
//! prometheus, python3, ...), tiny training jobs on configs/tiny-cpu.toml,
//! and readers of what a run leaves behind. On failure every assertion
//! prints the command, its stdout and stderr.
//!
//! Each test directory's `common/` re-exports this crate (`pub use
//! nf_testkit::*;`) beside what is its own: the raw rendezvous clients and
//! the fault-injection job of coordinator/tests, the in-process Parquet
//! fixtures of worker/tests, the dashboard readers of tests/tests.
//!
//! **Ports.** Every child binds a port the kernel picks (`--rdzv-port 0`,
//! `--metrics-port any`, `metrics.port = "any"`) and its address is read
//! back from the line it prints (`coordinator: rendezvous listening on
//! 127.0.0.1:PORT`, `rank R: metrics listening on ...`, see
//! docs/observability.md): [`Proc::listening`]. The one exception, the
//! Slurm script that derives endpoints from given ports, takes ports from
//! [`Ports::reserve`] (below the ephemeral range, held against other tests)
//! and a child that still finds one taken is started again on others
//! ([`retry_in_use`]).
//!
//! Modules:
//! - [`bins`] — the repository, and the built binaries (`NF_TEST_BIN_DIR`).
//! - [`proc`] — [`Proc`]: a child with captured output; [`run`], [`wait_for`].
//! - [`ports`] — `listening on` lines, [`Ports`] reserved, [`retry_in_use`].
//! - [`tools`] — external tools on PATH (`NF_REQUIRE_TOOLS`), `promtool check metrics`.
//! - [`http`] — a minimal HTTP GET and `/metrics` samples.
//! - [`job`] — [`TinyJob`]: `coordinator launch` on the tiny CPU config.
//! - [`runs`] — checkpoints, parameters and `metrics.jsonl` of finished runs.

pub mod bins;
pub mod http;
pub mod job;
pub mod ports;
pub mod proc;
pub mod runs;
pub mod tools;

pub use bins::*;
pub use http::*;
pub use job::*;
pub use ports::*;
pub use proc::*;
pub use runs::*;
pub use tools::*;
