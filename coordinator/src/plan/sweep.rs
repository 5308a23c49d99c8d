//! The table `coordinator plan` prints: every GPU count × overlap off/on ×
//! reduce dtype, and the network bandwidth per GPU the largest job needs
//! to reach a target efficiency.

use serde::Serialize;

use super::{predict, BucketTiming, Cluster, PlanError, Prediction, Result, Scenario, StepProfile, WireDtype};

/// What to sweep; `base` gives the accumulation, shard and gather dtype.
#[derive(Clone, Debug)]
pub struct Sweep {
    pub gpus: Vec<usize>,
    pub overlaps: Vec<bool>,
    pub reduces: Vec<WireDtype>,
    pub base: Scenario,
}

/// Every row of the sweep, GPU count outermost.
pub fn run(
    profile: &StepProfile,
    buckets: &[BucketTiming],
    cluster: &Cluster,
    sweep: &Sweep,
) -> Result<Vec<Prediction>> {
    if sweep.gpus.is_empty() {
        return Err(PlanError::Input("no GPU counts to plan for (--gpus is empty)".into()));
    }
    let mut rows = vec![];
    for &gpus in &sweep.gpus {
        for &overlap in &sweep.overlaps {
            for &reduce in &sweep.reduces {
                rows.push(predict(profile, buckets, cluster, &Scenario { gpus, overlap, reduce, ..sweep.base })?);
            }
        }
    }
    Ok(rows)
}

/// The network bandwidth per GPU a scenario needs for a target efficiency.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Needs {
    pub scenario: Scenario,
    pub target_efficiency: f64,
    /// `None`: the target is out of reach even when the network is as fast
    /// as the node (then NVLink, latency and the fixed step parts limit it).
    pub inter_gbps_per_gpu: Option<f64>,
    /// The efficiency with the network at the node's bandwidth.
    pub best_efficiency: f64,
}

/// Least `inter_gbps_per_gpu` with efficiency ≥ `target` for a multi-node
/// scenario (bisection: the efficiency never falls as the network gets
/// faster). `None` for a job that fits one node.
pub fn needed_network(
    profile: &StepProfile,
    buckets: &[BucketTiming],
    cluster: &Cluster,
    s: &Scenario,
    target: f64,
) -> Result<Option<Needs>> {
    if !(target.is_finite() && target > 0.0 && target <= 1.0) {
        return Err(PlanError::Input(format!("target efficiency {target} is not in (0, 1]")));
    }
    if s.gpus <= cluster.gpus_per_node {
        return Ok(None);
    }
    let eff = |inter: f64| -> Result<f64> {
        let c = Cluster { inter_gbps_per_gpu: inter, ..cluster.clone() };
        Ok(predict(profile, buckets, &c, s)?.efficiency)
    };
    // past intra / gpus_per_node the node's NVLink is the limit
    let mut hi = cluster.intra_gbps / cluster.gpus_per_node as f64;
    let best = eff(hi)?;
    if best < target {
        return Ok(Some(Needs {
            scenario: *s,
            target_efficiency: target,
            inter_gbps_per_gpu: None,
            best_efficiency: best,
        }));
    }
    let mut lo = hi * 1e-6;
    if eff(lo)? >= target {
        hi = lo;
    } else {
        for _ in 0..100 {
            let mid = (lo * hi).sqrt();
            if eff(mid)? >= target {
                hi = mid;
            } else {
                lo = mid;
            }
            if hi / lo < 1.0 + 1e-6 {
                break;
            }
        }
    }
    Ok(Some(Needs { scenario: *s, target_efficiency: target, inter_gbps_per_gpu: Some(hi), best_efficiency: best }))
}

/// The rows as a fixed-width table.
pub fn render(rows: &[Prediction]) -> String {
    let mut out = String::new();
    out.push_str(
        "  GPUs  nodes  bus GB/s  overlap  reduce   step ms  exposed comm ms  reduce ms  efficiency     tokens/s\n",
    );
    for r in rows {
        let s = &r.scenario;
        out.push_str(&format!(
            "  {:>4}  {:>5}  {:>8.1}  {:>7}  {:>6}  {:>8.1}  {:>15.2}  {:>9.1}  {:>9.1}%  {:>11.0}\n",
            s.gpus,
            r.link.nodes,
            r.link.busbw_gbps,
            if s.overlap { "on" } else { "off" },
            s.reduce.name(),
            r.step_ms,
            r.exposed_comm_ms,
            r.reduce_ms,
            r.efficiency * 100.0,
            r.tokens_per_s,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nf_worker::parallel::ShardMode;

    fn profile() -> StepProfile {
        StepProfile {
            forward_ms: 10.0,
            backward_ms: 20.0,
            optimizer_ms: 4.0,
            data_ms: 1.0,
            tokens: 1000.0,
            layers: 0,
            buckets: None,
        }
    }

    fn buckets() -> Vec<BucketTiming> {
        super::super::buckets_in_flat_order(&[12_500_000; 8], 20.0)
    }

    fn base(gpus: usize) -> Scenario {
        Scenario {
            gpus,
            overlap: true,
            accumulate: 1,
            reduce: WireDtype::Bf16,
            shard: ShardMode::None,
            gather: WireDtype::F32,
        }
    }

    #[test]
    fn the_needed_network_reaches_the_target_and_a_little_less_does_not() {
        let cluster = Cluster::default();
        let n = needed_network(&profile(), &buckets(), &cluster, &base(64), 0.9).unwrap().unwrap();
        let need = n.inter_gbps_per_gpu.expect("reachable");
        let at = |inter: f64| {
            let c = Cluster { inter_gbps_per_gpu: inter, ..cluster.clone() };
            predict(&profile(), &buckets(), &c, &base(64)).unwrap().efficiency
        };
        assert!(at(need) >= 0.9 && at(need * 0.99) < 0.9, "need {need}: {} / {}", at(need), at(need * 0.99));
        // one node needs no network
        assert!(needed_network(&profile(), &buckets(), &cluster, &base(8), 0.9).unwrap().is_none());
        // a target past what NVLink allows is reported as out of reach
        let n = needed_network(&profile(), &buckets(), &cluster, &base(64), 1.0).unwrap().unwrap();
        assert!(n.inter_gbps_per_gpu.is_none() && n.best_efficiency < 1.0, "{n:?}");
        let e = needed_network(&profile(), &buckets(), &cluster, &base(64), 1.5).unwrap_err().to_string();
        assert!(e.contains("1.5"), "{e}");
    }

    #[test]
    fn a_sweep_has_a_row_per_count_overlap_and_dtype_and_renders_each() {
        let sweep = Sweep {
            gpus: vec![1, 8, 16],
            overlaps: vec![false, true],
            reduces: vec![WireDtype::F32, WireDtype::Bf16],
            base: base(1),
        };
        let rows = run(&profile(), &buckets(), &Cluster::default(), &sweep).unwrap();
        assert_eq!(rows.len(), 12);
        assert_eq!(render(&rows).lines().count(), 13);
        let e =
            run(&profile(), &buckets(), &Cluster::default(), &Sweep { gpus: vec![], ..sweep }).unwrap_err().to_string();
        assert!(e.contains("--gpus"), "{e}");
    }
}
