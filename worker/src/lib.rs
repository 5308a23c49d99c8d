//! # nf-worker — one rank of a Next Forcing training job
//!
//! Modules (the table of contents):
//! - [`exit`]       — documented process exit codes (retry vs fatal)
//! - [`protocol`]   — worker ⇄ coordinator messages and framing
//! - [`collective`] — the `Collective` trait: threads, TCP, NCCL backends
//! - [`metrics`]    — metrics interface, Prometheus registry, `/metrics` server

pub mod collective;
pub mod exit;
pub mod metrics;
pub mod protocol;
