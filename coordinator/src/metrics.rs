//! Job-level metrics (`/metrics` on `--metrics-port`, default 9399) and the
//! Prometheus file_sd targets file for the workers' own endpoints.
//!
//! Metrics (DESIGN §6; help text on every one):
//! - `nf_workers_alive` — workers of the current generation running (or connected)
//! - `nf_restarts_total` — generations started after a failure
//! - `nf_rdzv_refused_total{reason}` — joins refused (token, version, rank_taken, ...)
//! - `nf_job_generation` — the current generation
//! - `nf_build_info{version}` — always 1
//!
//! Targets (`<out_dir>/prometheus-targets.json`), one group per rank so the
//! `rank` label rides along:
//! `[{"targets":["host:9400"],"labels":{"job":"nf-train","rank":"0"}}, ...]`,
//! written atomically (temp file + rename: Prometheus watches the file) each
//! time a rank of the current generation reports the address it bound, so it
//! lists the ranks that serve, at the ports they serve (`metrics.port = "any"`
//! included).

use std::path::Path;
use std::sync::Arc;

use nf_worker::metrics::http::MetricsServer;
use prometheus::{Encoder, IntCounter, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry, TextEncoder};

/// Default port of the coordinator's `/metrics` (workers use 9400 + local rank).
pub const DEFAULT_METRICS_PORT: u16 = 9399;

/// The coordinator's registry.
#[derive(Clone)]
pub struct JobMetrics {
    registry: Registry,
    pub workers_alive: IntGauge,
    pub restarts: IntCounter,
    pub refused: IntCounterVec,
    pub generation: IntGauge,
}

impl JobMetrics {
    pub fn new() -> prometheus::Result<Self> {
        let registry = Registry::new();
        let workers_alive = IntGauge::new(
            "nf_workers_alive",
            "Workers of the current generation that are running (launch) or connected (serve).",
        )?;
        let restarts = IntCounter::new("nf_restarts_total", "Generations started after a worker failure.")?;
        let refused = IntCounterVec::new(
            Opts::new(
                "nf_rdzv_refused_total",
                "Rendezvous joins refused, by reason (token, version, world, rank_range, rank_taken, pid, full).",
            ),
            &["reason"],
        )?;
        let generation = IntGauge::new("nf_job_generation", "Generation of the job: 0 at start, +1 per restart.")?;
        let build = IntGaugeVec::new(
            Opts::new("nf_build_info", "Build information of the coordinator; always 1."),
            &["version"],
        )?;
        build.with_label_values(&[env!("CARGO_PKG_VERSION")]).set(1);
        registry.register(Box::new(workers_alive.clone()))?;
        registry.register(Box::new(restarts.clone()))?;
        registry.register(Box::new(refused.clone()))?;
        registry.register(Box::new(generation.clone()))?;
        registry.register(Box::new(build))?;
        Ok(Self { registry, workers_alive, restarts, refused, generation })
    }

    /// The exposition text.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new().encode(&self.registry.gather(), &mut buf).expect("text encoding cannot fail");
        String::from_utf8(buf).expect("exposition text is UTF-8")
    }

    /// Serves `/metrics` on `bind` (e.g. `127.0.0.1:9399`).
    pub fn serve(&self, bind: &str) -> std::io::Result<MetricsServer> {
        let me = self.clone();
        MetricsServer::start(bind, Arc::new(move || me.render()))
    }
}

/// Where the targets file goes and what it says.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TargetsPlan {
    pub path: std::path::PathBuf,
    /// The `job` label (`job.name`).
    pub job: String,
}

/// The host Prometheus should scrape for a worker that joined from
/// `join_host` and bound `bind`: its host name when it bound all
/// interfaces, else the address it bound (loopback for local launches).
pub fn target_host(bind: &str, join_host: &str) -> String {
    let b = bind.trim().trim_start_matches('[').trim_end_matches(']');
    match b.parse::<std::net::IpAddr>() {
        Ok(ip) if ip.is_unspecified() => join_host.to_string(),
        Ok(std::net::IpAddr::V6(ip)) => format!("[{ip}]"),
        Ok(ip) => ip.to_string(),
        Err(_) if b.is_empty() => join_host.to_string(),
        Err(_) => b.to_string(),
    }
}

/// One worker's scrape target, from the address it reported binding
/// (`WorkerMsg::Metrics`): `metrics.port = "any"` and a base port read the
/// same.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Target {
    pub rank: usize,
    pub host: String,
    pub port: u16,
}

/// The file_sd JSON for `targets` (sorted by rank).
pub fn targets_json(targets: &[Target], job: &str) -> String {
    let mut sorted = targets.to_vec();
    sorted.sort_by_key(|t| t.rank);
    let groups: Vec<serde_json::Value> = sorted
        .iter()
        .map(|t| {
            serde_json::json!({
                "targets": [format!("{}:{}", t.host, t.port)],
                "labels": {"job": job, "rank": t.rank.to_string()},
            })
        })
        .collect();
    serde_json::to_string_pretty(&groups).expect("json")
}

/// Writes `text` to `path` atomically.
pub fn write_atomic(path: &Path, text: &str) -> std::io::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let tmp = path.with_extension("json.tmp");
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exposition_has_help_and_build_info() {
        let m = JobMetrics::new().unwrap();
        m.workers_alive.set(2);
        m.restarts.inc();
        m.refused.with_label_values(&["token"]).inc();
        let text = m.render();
        for name in
            ["nf_workers_alive", "nf_restarts_total", "nf_rdzv_refused_total", "nf_job_generation", "nf_build_info"]
        {
            assert!(text.contains(&format!("# HELP {name} ")), "{name} has no help:\n{text}");
        }
        assert!(text.contains("nf_workers_alive 2"));
        assert!(text.contains("nf_restarts_total 1"));
        assert!(text.contains(&format!("nf_build_info{{version=\"{}\"}} 1", env!("CARGO_PKG_VERSION"))));
    }

    #[test]
    fn target_hosts_follow_the_bind_address() {
        assert_eq!(target_host("127.0.0.1", "node07"), "127.0.0.1");
        assert_eq!(target_host("0.0.0.0", "node07"), "node07");
        assert_eq!(target_host("::", "node07"), "node07");
        assert_eq!(target_host("::1", "node07"), "[::1]");
        assert_eq!(target_host("", "node07"), "node07");
        assert_eq!(target_host("10.1.2.3", "node07"), "10.1.2.3");
    }

    #[test]
    fn targets_file_format() {
        let t = |rank, host: &str, port| Target { rank, host: host.into(), port };
        let json = targets_json(&[t(1, "n1", 9401), t(0, "n1", 9400), t(2, "n2", 9400)], "nf-train");
        let v: serde_json::Value = serde_json::from_str(&json).unwrap();
        assert_eq!(
            v,
            serde_json::json!([
                {"targets": ["n1:9400"], "labels": {"job": "nf-train", "rank": "0"}},
                {"targets": ["n1:9401"], "labels": {"job": "nf-train", "rank": "1"}},
                {"targets": ["n2:9400"], "labels": {"job": "nf-train", "rank": "2"}},
            ])
        );
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sub/prometheus-targets.json");
        write_atomic(&p, &json).unwrap();
        assert_eq!(std::fs::read_to_string(&p).unwrap(), json);
    }
}
