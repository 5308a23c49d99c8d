//! Metrics: one small interface, a Prometheus implementation, and the
//! `/metrics` endpoint.
//!
//! - [`http`] — the `GET /metrics` server thread

pub mod http;
