//! The metrics of live CPU training jobs (tiny preset, 8×8 synthetic data),
//! checked by the real tools:
//!
//! - `threads_job_endpoints_pass_promtool_and_plot` — `coordinator launch
//!   --cpu --world-size 2` (ranks as threads): `promtool check metrics` on
//!   both ranks' `/metrics`, every DESIGN §6 name with help text and all
//!   depths 0..3, then `worker plot` on the finished run's `metrics.jsonl`.
//!   About 20 s on 2 cores.
//! - `prometheus_scrapes_a_live_job` — `coordinator launch --cpu --workers 2`
//!   (worker processes, the coordinator's job metrics, and the file_sd targets
//!   file it writes) scraped every second by a real Prometheus on loopback
//!   that also evaluates deploy/prometheus/rules: `promtool check metrics` on
//!   the coordinator's and the workers' endpoints, `nf_train_loss` for depths
//!   0..3 on both ranks, steps advancing, recording rules producing series,
//!   every dashboard variable query returning the job and its ranks, and every
//!   dashboard panel expression returning data. About 40 s on 2 cores.
//!
//! Needs `promtool` and `prometheus` (Debian's prometheus package; scripts/test.sh
//! installs it).

mod common;

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use common::*;
use serde_json::Value;

/// Generous: two ranks share two cores (~1.5 s a step) and other tests run beside these.
const T: Duration = Duration::from_secs(240);

/// DESIGN §6: every worker endpoint serves these.
const WORKER_METRICS: &[&str] = &[
    "nf_train_loss",
    "nf_train_steps_total",
    "nf_train_samples_total",
    "nf_train_tokens_total",
    "nf_step_duration_seconds",
    "nf_allreduce_duration_seconds",
    "nf_data_wait_seconds",
    "nf_grad_norm",
    "nf_learning_rate",
    "nf_model_flops_utilization_ratio",
    "nf_chunk_size",
    "nf_data_skipped_rows_total",
    "nf_nonfinite_steps_total",
    "nf_checkpoint_last_success_timestamp_seconds",
    "nf_build_info",
];

/// The `--set`s of job `name` with its data and outputs under `dir`:
/// `steps` steps, each rank serving `/metrics` on a port the kernel picks.
fn job_sets(dir: &Path, name: &str, steps: u64) -> Vec<String> {
    let mut sets = tiny_sets(&dir.join("data"), &dir.join("out"));
    sets.extend([format!("job.name={name}"), format!("job.steps={steps}"), "metrics.port=any".into()]);
    sets
}

/// promtool, help text on every family, and the names of `required`.
fn check_exposition(what: &str, text: &str, required: &[&str], dump: &dyn Fn() -> String) {
    if let Err(e) = promtool_check_metrics(text) {
        panic!("{what}: {e}\n--- exposition ---\n{text}\n{}", dump());
    }
    let helped: BTreeSet<&str> =
        text.lines().filter_map(|l| l.strip_prefix("# HELP ")).filter_map(|l| l.split_whitespace().next()).collect();
    let typed: BTreeSet<&str> =
        text.lines().filter_map(|l| l.strip_prefix("# TYPE ")).filter_map(|l| l.split_whitespace().next()).collect();
    for t in &typed {
        assert!(helped.contains(t), "{what}: {t} has no help text\n{text}");
    }
    for name in required {
        assert!(typed.contains(name), "{what}: no {name}\n{text}");
    }
}

fn check_depths(what: &str, text: &str) {
    for d in 0..=3 {
        assert!(
            text.contains(&format!("nf_train_loss{{depth=\"{d}\",stream=\"video\"}}")),
            "{what}: no depth {d} video loss\n{text}"
        );
    }
}

#[test]
fn threads_job_endpoints_pass_promtool_and_plot() {
    // Each rank's address as it printed it (metrics.port = "any").
    let dir = tempfile::tempdir().unwrap();
    let mut sets = job_sets(dir.path(), "nf-obs-threads", 8);
    sets.push("checkpoint.every=4".into());
    let mut cmd = Command::new(bin("coordinator"));
    cmd.args(["launch", "--cpu", "--world-size", "2", "--config"]).arg(tiny_config());
    for s in &sets {
        cmd.args(["--set", s]);
    }
    let shown = format!("{cmd:?}");
    let mut job = Proc::spawn(&mut cmd, &shown);
    let addrs = [0, 1]
        .map(|r| job.listening(&format!("rank {r}: metrics"), T).unwrap_or_else(|e| panic!("{e:?}\n{}", job.dump())));
    for rank in 0..2u16 {
        let addr = addrs[rank as usize].to_string();
        let mut text = String::new();
        wait_for(
            &format!("rank {rank} at {addr} to report 2 steps"),
            T,
            || job.dump(),
            || {
                text = metrics_text(&addr);
                sample(&text, "nf_train_steps_total").is_some_and(|s| s >= 2.0)
            },
        );
        check_exposition(&format!("rank {rank} /metrics"), &text, WORKER_METRICS, &|| job.dump());
        check_depths(&format!("rank {rank}"), &text);
        assert!(text.contains(&format!("rank=\"{rank}\"")), "rank {rank}: nf_build_info names another rank\n{text}");
    }
    let code = job.wait_exit(T);
    assert_eq!(code, 0, "{}", job.dump());

    let out = dir.path().join("out");
    let png = dir.path().join("plots/loss.png");
    let printed = run_ok(Command::new(bin("worker")).args(["plot", "--run"]).arg(&out).arg("--out").arg(&png), T);
    assert_eq!(printed.trim(), png.display().to_string());
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
    assert_eq!(u32::from_be_bytes(bytes[16..20].try_into().unwrap()), 1200);
    // a log line per step, all of them plotted
    let lines = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap().lines().count();
    assert_eq!(lines, 8);
}

/// A Prometheus server on loopback; stopped when dropped.
struct Prometheus {
    proc: Proc,
    addr: String,
}

impl Prometheus {
    /// Starts `prometheus` on `config` with its data in `dir`, and waits until ready.
    fn start(config: &Path, dir: &Path) -> Prometheus {
        let exe = require_tool("prometheus", "apt-get install prometheus");
        let mut cmd = Command::new(exe);
        cmd.arg(format!("--config.file={}", config.display()))
            .arg(format!("--storage.tsdb.path={}", dir.join("tsdb").display()))
            .arg("--web.listen-address=127.0.0.1:0")
            .arg("--storage.tsdb.retention.time=1h");
        let shown = format!("{cmd:?}");
        let proc = Proc::spawn(&mut cmd, &shown);
        // the port it bound: `... msg="Listening on" address=127.0.0.1:PORT` on stderr
        let line = proc.wait_stderr("msg=\"Listening on\"", Duration::from_secs(60));
        let addr = line.split(" address=").nth(1).and_then(|a| a.split_whitespace().next());
        let addr = addr.unwrap_or_else(|| panic!("no address in {line:?}\n{}", proc.dump())).to_string();
        let p = Prometheus { proc, addr };
        wait_for(
            "Prometheus to be ready",
            Duration::from_secs(60),
            || p.proc.dump(),
            || matches!(http_get(&p.addr, "/-/ready"), Ok((200, _))),
        );
        p
    }

    /// GET an API path; the parsed `data` of a successful answer.
    fn api(&self, path: &str) -> Result<Value, String> {
        let (code, body) = http_get(&self.addr, path).map_err(|e| format!("GET {path}: {e}"))?;
        let v: Value = serde_json::from_str(&body).map_err(|e| format!("GET {path}: {code} {e}: {body}"))?;
        if v["status"] != "success" {
            return Err(format!("GET {path}: {code} {body}"));
        }
        Ok(v["data"].clone())
    }

    /// An instant query's result vector (or scalar as a one-element vector).
    fn query(&self, expr: &str) -> Result<Vec<Value>, String> {
        let d =
            self.api(&format!("/api/v1/query?query={}", urlencode(expr))).map_err(|e| format!("query {expr}: {e}"))?;
        Ok(match d["resultType"].as_str() {
            Some("vector") | Some("matrix") => d["result"].as_array().cloned().unwrap_or_default(),
            Some("scalar") | Some("string") => vec![d["result"].clone()],
            other => return Err(format!("query {expr}: result type {other:?}")),
        })
    }

    /// The value of a one-series query, if it has one.
    fn value(&self, expr: &str) -> Option<f64> {
        let r = self.query(expr).ok()?;
        r.first()?["value"][1].as_str()?.parse().ok()
    }
}

/// `label_values(selector, label)` → (selector, label).
fn parse_label_values(q: &str) -> (String, String) {
    let inner = q
        .trim()
        .strip_prefix("label_values(")
        .and_then(|r| r.strip_suffix(')'))
        .unwrap_or_else(|| panic!("not a label_values query: {q}"));
    let (sel, label) = inner.rsplit_once(',').unwrap_or_else(|| panic!("label_values without a label: {q}"));
    (sel.trim().to_string(), label.trim().to_string())
}

#[test]
fn prometheus_scrapes_a_live_job() {
    let job_name = format!("nf-obs-{}", std::process::id());
    // The job: a coordinator and two worker processes, every endpoint on a
    // port the kernel picks; the workers report theirs to the coordinator,
    // whose targets file lists them.
    let dir = tempfile::tempdir().unwrap();
    let mut sets = job_sets(dir.path(), &job_name, 200);
    sets.extend(["checkpoint.every=3".to_string(), "parallel.collective_timeout_ms=60000".to_string()]);
    let mut cmd = Command::new(bin("coordinator"));
    cmd.args(["launch", "--cpu", "--workers", "2", "--config"])
        .arg(tiny_config())
        .arg("--worker-bin")
        .arg(bin("worker"))
        .args(["--rdzv-port", "0", "--metrics-port", "any", "--tee", "all"]);
    for s in &sets {
        cmd.args(["--set", s]);
    }
    let shown = format!("{cmd:?}");
    let mut job = Proc::spawn(&mut cmd, &shown);
    let listening = |job: &mut Proc, who: &str| {
        job.listening(who, T).unwrap_or_else(|e| panic!("{e:?}\n{}", job.dump())).to_string()
    };
    let coord_addr = listening(&mut job, "coordinator: metrics");
    // the workers' lines come teed, `[rank r] rank r: metrics listening on ...`
    let printed: Vec<String> = (0..2).map(|r| listening(&mut job, &format!("rank {r}: metrics"))).collect();

    // file_sd, as deploy/slurm/train.sbatch publishes it: the coordinator's
    // targets file linked into targets/, the coordinator's own target beside it
    let targets_file = dir.path().join("out/prometheus-targets.json");
    // rewritten as each rank reports the port it bound: wait for both
    let listed = || -> Vec<String> {
        let text = std::fs::read_to_string(&targets_file).unwrap_or_default();
        let v: Value = serde_json::from_str(&text).unwrap_or(Value::Null);
        v.as_array().into_iter().flatten().filter_map(|g| g["targets"][0].as_str().map(String::from)).collect()
    };
    wait_for("prometheus-targets.json to list both ranks", T, || job.dump(), || listed().len() == 2);
    let tdir = dir.path().join("prom/targets");
    std::fs::create_dir_all(&tdir).unwrap();
    std::os::unix::fs::symlink(&targets_file, tdir.join("workers.json")).unwrap();
    std::fs::write(
        tdir.join("coordinator.json"),
        serde_json::json!([{"targets": [coord_addr], "labels": {"job": job_name, "role": "coordinator"}}]).to_string(),
    )
    .unwrap();
    let config = dir.path().join("prom/prometheus.yml");
    std::fs::write(
        &config,
        format!(
            "global:\n  scrape_interval: 1s\n  scrape_timeout: 1s\n  evaluation_interval: 1s\nrule_files:\n  - {}\n\
             scrape_configs:\n  - job_name: nf-train\n    file_sd_configs:\n      - files: ['{}/*.json']\n        refresh_interval: 1s\n",
            repo("deploy/prometheus/rules/training.rules.yml").display(),
            tdir.display()
        ),
    )
    .unwrap();
    let prom = Prometheus::start(&config, &dir.path().join("prom"));
    let dump = || format!("{}\n--- prometheus ---\n{}", job.dump(), prom.proc.dump());

    // promtool on every live endpoint: the coordinator's and the workers' (from the targets file)
    let worker_addrs = listed();
    assert_eq!(worker_addrs, printed, "the targets file lists what each rank bound, in rank order");
    let mut text = String::new();
    wait_for("the coordinator's /metrics", T, dump, || {
        text = metrics_text(&coord_addr);
        sample(&text, "nf_workers_alive").is_some_and(|n| n == 2.0)
    });
    check_exposition("coordinator /metrics", &text, &["nf_workers_alive", "nf_restarts_total", "nf_build_info"], &dump);
    for (rank, addr) in worker_addrs.iter().enumerate() {
        let addr = addr.replace("localhost", "127.0.0.1");
        wait_for(&format!("rank {rank} at {addr} (file_sd target) to report a step"), T, dump, || {
            text = metrics_text(&addr);
            sample(&text, "nf_train_steps_total").is_some_and(|s| s >= 1.0)
        });
        check_exposition(&format!("rank {rank} /metrics"), &text, WORKER_METRICS, &dump);
    }

    // Prometheus sees all three targets and every depth of both ranks
    let j = &job_name;
    wait_for("3 targets up in Prometheus", T, dump, || {
        prom.value(&format!("count(up{{job=\"{j}\"}} == 1)")) == Some(3.0)
    });
    wait_for("nf_train_loss for depths 0..3 on both ranks", T, dump, || {
        let r = prom
            .query(&format!("count by (depth) (nf_train_loss{{job=\"{j}\", stream=\"video\"}})"))
            .unwrap_or_default();
        let depths: BTreeSet<String> = r
            .iter()
            .filter(|s| s["value"][1] == "2")
            .filter_map(|s| s["metric"]["depth"].as_str().map(String::from))
            .collect();
        depths == ["0", "1", "2", "3"].iter().map(|s| s.to_string()).collect()
    });
    // steps advance
    let steps = || prom.value(&format!("max(nf_train_steps_total{{job=\"{j}\"}})")).unwrap_or(0.0);
    let first = steps();
    wait_for(&format!("steps to advance past {first} in Prometheus"), T, dump, || steps() > first);
    // a checkpoint (every 3 steps) and the recording rules
    wait_for("a checkpoint timestamp", T, dump, || {
        prom.value(&format!("max(nf_checkpoint_last_success_timestamp_seconds{{job=\"{j}\"}})"))
            .is_some_and(|t| t > 0.0)
    });
    for rec in [
        "job:nf_train_samples:rate1m",
        "job:nf_train_loss_mcp_to_main:ratio",
        "rank:nf_busy_seconds_per_step:rate5m",
        "job:nf_checkpoint_age_seconds",
    ] {
        wait_for(&format!("recorded series {rec}"), T, dump, || {
            prom.query(&format!("{rec}{{job=\"{j}\"}}")).is_ok_and(|r| !r.is_empty())
        });
    }

    // the dashboards against this Prometheus
    let t0 = Instant::now();
    for (path, d) in dashboards() {
        for (name, q) in variable_queries(&d) {
            let (sel, label) = parse_label_values(&substitute(&q, j, ".*"));
            let values = prom
                .api(&format!("/api/v1/label/{label}/values?match[]={}", urlencode(&sel)))
                .unwrap_or_else(|e| panic!("${name}: {e}"));
            let values: BTreeSet<&str> = values.as_array().unwrap().iter().filter_map(Value::as_str).collect();
            let want: &[&str] = if name == "job" { &[j.as_str()] } else { &["0", "1"] };
            for w in want {
                assert!(values.contains(w), "{}: variable ${name} ({q}) gives {values:?}, not {w}", path.display());
            }
        }
        // every expression parses; every panel returns data (retried while
        // the rate windows fill)
        let mut pending = dashboard_exprs(&d);
        let mut failures = vec![];
        while !pending.is_empty() {
            failures.clear();
            pending.retain(|e| {
                let expr = substitute(&e.expr, j, ".*");
                match prom.query(&expr) {
                    Err(err) => panic!("{}: {} does not evaluate: {err}", path.display(), e.what),
                    Ok(r) if r.is_empty() && e.must_return_data => {
                        failures.push(format!("{}: {expr}", e.what));
                        true
                    }
                    Ok(_) => false,
                }
            });
            if !pending.is_empty() {
                assert!(
                    t0.elapsed() < Duration::from_secs(60),
                    "{}: panels without data:\n{}\n{}",
                    path.display(),
                    failures.join("\n"),
                    dump()
                );
                std::thread::sleep(Duration::from_secs(1));
            }
        }
    }

    // SIGTERM: every worker checkpoints and exits 6 (preempted), and so does the job
    job.signal(libc::SIGTERM);
    let code = job.wait_exit(T);
    assert!(code == 6 || code == 0, "coordinator exit code {code} after SIGTERM\n{}", job.dump());
}
