//! # nf-worker — one rank of a Next Forcing training job
//!
//! Modules (the table of contents):
//! - [`protocol`]   — worker ⇄ coordinator messages and framing
//! - [`collective`] — the `Collective` trait: threads, TCP, NCCL backends
//! - [`metrics`]    — metrics interface, Prometheus registry, `/metrics` server

pub mod collective;
pub mod metrics;
pub mod protocol;
