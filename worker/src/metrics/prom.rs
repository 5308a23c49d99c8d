//! The Prometheus registry of one worker (DESIGN §6 names, help text on
//! every metric). Every rank serves its own registry at
//! `metrics_port + local_rank`; losses are the global (rank-averaged)
//! values, timings are this rank's.

use std::collections::BTreeMap;
use std::sync::Mutex;

use prometheus::{
    exponential_buckets, Counter, CounterVec, Encoder, Gauge, GaugeVec, Histogram, HistogramOpts, HistogramVec, Opts,
    Registry, TextEncoder,
};

use super::{Metrics, StepReport};

pub struct PromMetrics {
    registry: Registry,
    loss: GaugeVec,
    steps: Counter,
    samples: Counter,
    tokens: Counter,
    step_duration: Histogram,
    phase_duration: HistogramVec,
    allreduce: Histogram,
    comm_wait: Histogram,
    data_wait: Histogram,
    grad_norm: Gauge,
    lr: Gauge,
    mfu: Gauge,
    chunk: Gauge,
    chunk_steps: CounterVec,
    skipped: CounterVec,
    skipped_seen: Mutex<BTreeMap<String, u64>>,
    nonfinite: Counter,
    ckpt_ts: Gauge,
    ckpt_fail: Counter,
    mcp_depths: usize,
}

fn seconds_buckets() -> Vec<f64> {
    // 1 ms … ~130 s
    exponential_buckets(0.001, 2.0, 18).expect("valid buckets")
}

impl PromMetrics {
    /// A registry for `rank`, pre-creating the label values of `mcp_depths`
    /// depths and of the action stream (if `actions`).
    pub fn new(rank: usize, mcp_depths: usize, actions: bool, backend: &str, device: &str) -> prometheus::Result<Self> {
        let r = Registry::new();
        let reg = |c: Box<dyn prometheus::core::Collector>| r.register(c);
        let loss = GaugeVec::new(
            Opts::new("nf_train_loss", "Training loss of the last step, averaged over ranks (depth 0 = main model, 1..K = MCP depths; an MCP depth reads 0 in a step whose chunk size leaves it no frames)."),
            &["stream", "depth"],
        )?;
        let steps = Counter::new("nf_train_steps_total", "Optimizer steps completed.")?;
        let samples = Counter::new("nf_train_samples_total", "Training samples consumed by the whole job.")?;
        let tokens = Counter::new("nf_train_tokens_total", "Training-sequence tokens processed by the whole job.")?;
        let step_duration = Histogram::with_opts(
            HistogramOpts::new("nf_step_duration_seconds", "Wall time of one training step on this rank.")
                .buckets(seconds_buckets()),
        )?;
        let phase_duration = HistogramVec::new(
            HistogramOpts::new(
                "nf_step_phase_duration_seconds",
                "Wall time of each phase of a training step on this rank.",
            )
            .buckets(seconds_buckets()),
            &["phase"],
        )?;
        let allreduce = Histogram::with_opts(
            HistogramOpts::new(
                "nf_allreduce_duration_seconds",
                "Time spent in gradient collectives per step on this rank.",
            )
            .buckets(seconds_buckets()),
        )?;
        let comm_wait = Histogram::with_opts(
            HistogramOpts::new(
                "nf_comm_wait_seconds",
                "Time a step waited for gradient communication on this rank: what the backward did not hide (parallel.overlap).",
            )
            .buckets(seconds_buckets()),
        )?;
        let data_wait = Histogram::with_opts(
            HistogramOpts::new(
                "nf_data_wait_seconds",
                "Time the training loop waited for its batch per step on this rank.",
            )
            .buckets(seconds_buckets()),
        )?;
        let grad_norm = Gauge::new("nf_grad_norm", "Global L2 norm of the averaged gradient, before clipping.")?;
        let lr = Gauge::new("nf_learning_rate", "Learning rate of the last step.")?;
        let mfu = Gauge::new(
            "nf_model_flops_utilization_ratio",
            "Model FLOPs utilisation of the last step: achieved model FLOP/s over the device peak.",
        )?;
        let chunk = Gauge::new("nf_chunk_size", "Chunk size M (latent frames per chunk) of the last step.")?;
        let chunk_steps =
            CounterVec::new(Opts::new("nf_chunk_size_steps_total", "Steps trained at each chunk size M."), &["m"])?;
        let skipped = CounterVec::new(
            Opts::new("nf_data_skipped_rows_total", "Data rows skipped as unusable, by reason."),
            &["reason"],
        )?;
        let nonfinite = Counter::new(
            "nf_nonfinite_steps_total",
            "Steps skipped on every rank because a loss or gradient was not finite.",
        )?;
        let ckpt_ts =
            Gauge::new("nf_checkpoint_last_success_timestamp_seconds", "Unix time of the last successful checkpoint.")?;
        let ckpt_fail =
            Counter::new("nf_checkpoint_failures_total", "Checkpoint saves that failed (training continued).")?;
        let build = GaugeVec::new(
            Opts::new("nf_build_info", "Build and runtime information (value 1)."),
            &["version", "backend", "device", "rank"],
        )?;
        build.with_label_values(&[env!("CARGO_PKG_VERSION"), backend, device, &rank.to_string()]).set(1.0);
        for c in [
            Box::new(loss.clone()) as Box<dyn prometheus::core::Collector>,
            Box::new(steps.clone()),
            Box::new(samples.clone()),
            Box::new(tokens.clone()),
            Box::new(step_duration.clone()),
            Box::new(phase_duration.clone()),
            Box::new(allreduce.clone()),
            Box::new(comm_wait.clone()),
            Box::new(data_wait.clone()),
            Box::new(grad_norm.clone()),
            Box::new(lr.clone()),
            Box::new(mfu.clone()),
            Box::new(chunk.clone()),
            Box::new(chunk_steps.clone()),
            Box::new(skipped.clone()),
            Box::new(nonfinite.clone()),
            Box::new(ckpt_ts.clone()),
            Box::new(ckpt_fail.clone()),
            Box::new(build),
        ] {
            reg(c)?;
        }
        // pre-create label values so every series exists from the start
        loss.with_label_values(&["video", "0"]);
        if actions {
            loss.with_label_values(&["action", "0"]);
        }
        for k in 1..=mcp_depths {
            loss.with_label_values(&["video", &k.to_string()]);
        }
        for m in 1..=4 {
            chunk_steps.with_label_values(&[&m.to_string()]);
        }
        for p in ["data", "forward", "backward", "allreduce", "optimizer"] {
            phase_duration.with_label_values(&[p]);
        }
        // every skip reason at 0, so `increase()` sees the first skipped row
        // and dashboards show 0 rather than "no data"
        for r in nf_dataset::SkipReason::ALL {
            skipped.with_label_values(&[r.label()]);
        }
        Ok(Self {
            registry: r,
            loss,
            steps,
            samples,
            tokens,
            step_duration,
            phase_duration,
            allreduce,
            comm_wait,
            data_wait,
            grad_norm,
            lr,
            mfu,
            chunk,
            chunk_steps,
            skipped,
            skipped_seen: Mutex::new(BTreeMap::new()),
            nonfinite,
            ckpt_ts,
            ckpt_fail,
            mcp_depths,
        })
    }

    /// The exposition text (Prometheus text format 0.0.4).
    pub fn render(&self) -> String {
        let mut buf = vec![];
        TextEncoder::new().encode(&self.registry.gather(), &mut buf).expect("text encoding never fails");
        String::from_utf8(buf).expect("exposition is UTF-8")
    }
}

impl Metrics for PromMetrics {
    fn step(&self, r: &StepReport) {
        if let Some(l) = &r.losses {
            self.loss.with_label_values(&["video", "0"]).set(l.video);
            if let Some(a) = l.action {
                self.loss.with_label_values(&["action", "0"]).set(a);
            }
            for (k, v) in l.mcp.iter().enumerate().take(self.mcp_depths) {
                // a depth with no valid frame this step (k·M ≥ F) keeps its last measured value
                if l.mcp_active.get(k).copied().unwrap_or(true) {
                    self.loss.with_label_values(&["video", &(k + 1).to_string()]).set(*v);
                }
            }
        }
        self.steps.inc();
        self.samples.inc_by(r.samples as f64);
        self.tokens.inc_by(r.tokens as f64);
        self.step_duration.observe(r.step_seconds);
        for (p, v) in [
            ("data", r.data_wait_seconds),
            ("forward", r.forward_seconds),
            ("backward", r.backward_seconds),
            // the time the step spent on communication beyond its backward, so the phases add up
            ("allreduce", r.comm_wait_seconds),
            ("optimizer", r.optimizer_seconds),
        ] {
            self.phase_duration.with_label_values(&[p]).observe(v);
        }
        self.allreduce.observe(r.allreduce_seconds);
        self.comm_wait.observe(r.comm_wait_seconds);
        self.data_wait.observe(r.data_wait_seconds);
        self.grad_norm.set(r.grad_norm);
        self.lr.set(r.learning_rate);
        if let Some(m) = r.mfu {
            self.mfu.set(m);
        }
        self.chunk.set(r.chunk_size as f64);
        self.chunk_steps.with_label_values(&[&r.chunk_size.to_string()]).inc();
    }

    fn nonfinite_step(&self) {
        self.nonfinite.inc();
    }

    fn data_skipped(&self, totals: &BTreeMap<String, u64>) {
        let mut seen = self.skipped_seen.lock().unwrap_or_else(|p| p.into_inner());
        for (reason, &n) in totals {
            let prev = seen.entry(reason.clone()).or_insert(0);
            if n > *prev {
                self.skipped.with_label_values(&[reason]).inc_by((n - *prev) as f64);
                *prev = n;
            }
        }
    }

    fn checkpoint_saved(&self, unix_seconds: f64) {
        self.ckpt_ts.set(unix_seconds);
    }

    fn checkpoint_failed(&self) {
        self.ckpt_fail.inc();
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nf_model::LossValues;

    #[test]
    fn exposition_has_every_depth_and_help_text() {
        let m = PromMetrics::new(0, 3, true, "threads", "cpu").unwrap();
        m.step(&StepReport {
            step: 1,
            losses: Some(LossValues {
                video: 1.0,
                action: Some(0.5),
                mcp: vec![1.1, 1.2, 1.3],
                total: 3.0,
                mcp_active: vec![],
            }),
            samples: 4,
            tokens: 100,
            chunk_size: 2,
            ..Default::default()
        });
        let mut totals = BTreeMap::new();
        totals.insert("nonfinite".to_string(), 2u64);
        m.data_skipped(&totals);
        m.data_skipped(&totals);
        let t = m.render();
        for d in 0..=3 {
            assert!(t.contains(&format!("nf_train_loss{{depth=\"{d}\",stream=\"video\"}}")), "{t}");
        }
        assert!(t.contains("nf_data_skipped_rows_total{reason=\"nonfinite\"} 2"), "{t}");
        assert!(t.contains("nf_data_skipped_rows_total{reason=\"decode_error\"} 0"), "{t}");
        assert!(t.contains("# HELP nf_train_steps_total"));
        assert!(t.contains("nf_train_tokens_total 100"));
    }
}
