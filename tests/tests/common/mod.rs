//! Fixtures of the workspace integration tests: the shared harness
//! (nf-testkit, re-exported: the real binaries, child processes with
//! captured output, ports, HTTP, the external tools, tiny jobs and run
//! readers) and, here, the readers of the Grafana dashboards and their
//! provisioning that the deploy and live-metrics tests check.
//!
//! On failure every assertion prints the command, its stdout and stderr.
#![allow(dead_code)]

use std::path::PathBuf;

pub use nf_testkit::*;

// ------------------------------------------------------------- dashboards

/// The datasource uid the provisioning YAML gives Prometheus.
pub fn provisioned_datasource_uid() -> String {
    let p = repo("dashboards/grafana/provisioning/datasources/prometheus.yaml");
    let text = std::fs::read_to_string(&p).unwrap();
    let uids: Vec<&str> = text.lines().filter_map(|l| l.trim().strip_prefix("uid:")).map(str::trim).collect();
    assert_eq!(uids.len(), 1, "{}: expected exactly one datasource uid, found {uids:?}", p.display());
    uids[0].trim_matches(['"', '\'']).to_string()
}

/// Every dashboard JSON under dashboards/grafana/dashboards/.
pub fn dashboards() -> Vec<(PathBuf, serde_json::Value)> {
    let dir = repo("dashboards/grafana/dashboards");
    let mut out = vec![];
    for e in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "json") {
            let v = serde_json::from_str(&std::fs::read_to_string(&p).unwrap())
                .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
            out.push((p, v));
        }
    }
    assert!(!out.is_empty(), "no dashboards in {}", dir.display());
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// Every panel of a dashboard, rows' nested panels included.
pub fn panels(dash: &serde_json::Value) -> Vec<&serde_json::Value> {
    let mut out = vec![];
    for p in dash["panels"].as_array().into_iter().flatten() {
        out.push(p);
        for q in p["panels"].as_array().into_iter().flatten() {
            out.push(q);
        }
    }
    out
}

/// One PromQL expression of a dashboard: where it is, and the text.
#[derive(Clone, Debug)]
pub struct DashExpr {
    pub what: String,
    pub expr: String,
    /// Panel targets must return data; annotation and variable queries need only parse.
    pub must_return_data: bool,
}

/// Every PromQL expression of a dashboard: panel targets and annotations
/// (variables' `label_values(...)` are separate: [`variable_queries`]).
pub fn dashboard_exprs(dash: &serde_json::Value) -> Vec<DashExpr> {
    let mut out = vec![];
    for p in panels(dash) {
        for t in p["targets"].as_array().into_iter().flatten() {
            out.push(DashExpr {
                what: format!(
                    "panel {} {:?} target {}",
                    p["id"],
                    p["title"].as_str().unwrap_or(""),
                    t["refId"].as_str().unwrap_or("?")
                ),
                expr: t["expr"].as_str().unwrap_or("").to_string(),
                must_return_data: true,
            });
        }
    }
    for a in dash["annotations"]["list"].as_array().into_iter().flatten() {
        if let Some(e) = a["expr"].as_str() {
            out.push(DashExpr {
                what: format!("annotation {:?}", a["name"].as_str().unwrap_or("")),
                expr: e.to_string(),
                must_return_data: false,
            });
        }
    }
    out
}

/// `(variable name, label_values query)` of the dashboard's query variables.
pub fn variable_queries(dash: &serde_json::Value) -> Vec<(String, String)> {
    dash["templating"]["list"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|v| v["type"] == "query")
        .map(|v| {
            let q = v["query"]["query"].as_str().or_else(|| v["query"].as_str()).unwrap_or("").to_string();
            (v["name"].as_str().unwrap_or("").to_string(), q)
        })
        .collect()
}

/// Grafana's built-in variables a panel may use.
pub const BUILTIN_VARIABLES: &[&str] = &[
    "__rate_interval",
    "__interval",
    "__interval_ms",
    "__range",
    "__range_s",
    "__range_ms",
    "__dashboard",
    "__from",
    "__to",
];

/// The `$name`, `${name}` and `[[name]]` variable references in `expr`.
pub fn variable_refs(expr: &str) -> Vec<String> {
    let b = expr.as_bytes();
    let word =
        |i: usize| -> String { expr[i..].chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect() };
    let mut out = vec![];
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'$' {
            let start = if b.get(i + 1) == Some(&b'{') { i + 2 } else { i + 1 };
            let w = word(start);
            if !w.is_empty() {
                out.push(w);
            }
        } else if b[i] == b'[' && b.get(i + 1) == Some(&b'[') {
            let w = word(i + 2);
            if !w.is_empty() {
                out.push(w);
            }
        }
        i += 1;
    }
    out
}

/// `expr` with the dashboard variables replaced by concrete values, as
/// Grafana would send it (`$rank` with "All" is the regex `.*`).
pub fn substitute(expr: &str, job: &str, rank: &str) -> String {
    let mut s = expr.to_string();
    // longest names first, so `$__range` does not eat `$__range_s`
    for (name, value) in [
        ("__rate_interval", "10s"),
        ("__interval_ms", "5000"),
        ("__interval", "5s"),
        ("__range_s", "300"),
        ("__range", "5m"),
        ("job", job),
        ("rank", rank),
    ] {
        s = s
            .replace(&format!("${{{name}}}"), value)
            .replace(&format!("${name}"), value)
            .replace(&format!("[[{name}]]"), value);
    }
    s
}
