//! The console view of training on rank 0: a progress bar when stderr is a
//! terminal, one line every `log_every` steps otherwise (logs, CI, a
//! coordinator that forwards output). Both show the step, every loss term
//! per depth, tokens/s and the ETA.

use std::io::IsTerminal;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use nf_model::LossValues;

pub struct Progress {
    bar: Option<ProgressBar>,
    total: u64,
    log_every: u64,
    start: Instant,
    start_step: u64,
}

/// `video 0.412 action 0.301 mcp1 0.552 mcp2 0.611 mcp3 0.640 total 1.130`
pub fn format_losses(l: &LossValues) -> String {
    let mut s = format!("video {:.4}", l.video);
    if let Some(a) = l.action {
        s += &format!(" action {a:.4}");
    }
    for (k, v) in l.mcp.iter().enumerate() {
        if l.mcp_active.get(k).copied().unwrap_or(true) {
            s += &format!(" mcp{} {v:.4}", k + 1);
        } else {
            s += &format!(" mcp{} -", k + 1);
        }
    }
    s + &format!(" total {:.4}", l.total)
}

pub fn format_duration(d: Duration) -> String {
    let s = d.as_secs();
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{}s", s)
    }
}

impl Progress {
    /// `enabled`: whether this rank prints at all (rank 0).
    pub fn new(enabled: bool, start_step: u64, total: u64, log_every: u64) -> Self {
        let bar = (enabled && std::io::stderr().is_terminal()).then(|| {
            let b = ProgressBar::new(total);
            b.set_style(
                ProgressStyle::with_template("{bar:30.cyan/blue} {pos}/{len} {msg} [{elapsed_precise} eta {eta}]")
                    .expect("valid template"),
            );
            b.set_position(start_step);
            b
        });
        Self { bar, total, log_every: if enabled { log_every.max(1) } else { 0 }, start: Instant::now(), start_step }
    }

    /// After step `step` (1-based count of completed steps).
    pub fn update(&self, step: u64, losses: &LossValues, tokens_per_s: f64, chunk: usize) {
        let msg = format!("{} | M={chunk} | {:.0} tok/s", format_losses(losses), tokens_per_s);
        if let Some(b) = &self.bar {
            b.set_position(step);
            b.set_message(msg);
        } else if self.log_every > 0 && (step.is_multiple_of(self.log_every) || step == self.total) {
            let done = step.saturating_sub(self.start_step).max(1) as f64;
            let per = self.start.elapsed().as_secs_f64() / done;
            let eta = Duration::from_secs_f64(per * self.total.saturating_sub(step) as f64);
            println!("step {step}/{} | {msg} | eta {}", self.total, format_duration(eta));
        }
    }

    pub fn note(&self, line: &str) {
        match &self.bar {
            Some(b) => b.println(line),
            None if self.log_every > 0 => println!("{line}"),
            None => {}
        }
    }

    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish();
        }
    }
}
