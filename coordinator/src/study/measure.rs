//! What a study's evaluation measures besides the rollout
//! (`nf_worker::tools::eval`): the main model's validation loss on held-out
//! clips, the trivial predictors' rollout errors it is read against, and
//! the training losses of the segment that led to it.

use std::path::Path;

use anyhow::bail;
use candle_core::Tensor;
use nf_dataset::Clip;
use nf_model::{Batch, Objective, WanModel};
use nf_worker::RunConfig;

use super::StudyConfig;

/// What a run's `metrics.jsonl` says of the steps in `(from, to]`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Segment {
    /// The mean video loss term.
    pub video: Option<f64>,
    /// Each MCP depth's mean over the steps where it was active.
    pub mcp: Vec<Option<f64>>,
    /// The steps' own time, summed (`step_seconds`): what the segment's
    /// wall time is read against (the rest is starting, resuming and saving).
    pub step_seconds: Option<f64>,
}

/// The segment `(from, to]` of a run's `metrics.jsonl`. A step logged twice
/// (a call cut after it and before its checkpoint, then resumed: the same
/// step again) counts once, as its last row.
pub fn segment(metrics: &Path, from: u64, to: u64) -> Segment {
    let Ok(text) = std::fs::read_to_string(metrics) else {
        return Segment::default();
    };
    let rows: std::collections::BTreeMap<u64, serde_json::Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter_map(|row| row["step"].as_u64().filter(|&s| s > from && s <= to).map(|s| (s, row)))
        .collect();
    let (mut video, mut n) = (0.0, 0usize);
    let (mut secs, mut timed) = (0.0, 0usize);
    let mut depths: Vec<(f64, usize)> = vec![];
    for row in rows.values() {
        let l = &row["losses"];
        if let Some(v) = l["video"].as_f64() {
            video += v;
            n += 1;
        }
        if let Some(t) = row["step_seconds"].as_f64() {
            secs += t;
            timed += 1;
        }
        let mcp = l["mcp"].as_array().cloned().unwrap_or_default();
        let active = l["mcp_active"].as_array().cloned().unwrap_or_default();
        if depths.len() < mcp.len() {
            depths.resize(mcp.len(), (0.0, 0));
        }
        for (d, v) in mcp.iter().enumerate() {
            if active.get(d).and_then(|a| a.as_bool()).unwrap_or(true) {
                if let Some(v) = v.as_f64() {
                    depths[d].0 += v;
                    depths[d].1 += 1;
                }
            }
        }
    }
    let mean = |(s, k): (f64, usize)| (k > 0).then(|| s / k as f64);
    Segment {
        video: mean((video, n)),
        mcp: depths.into_iter().map(mean).collect(),
        step_seconds: (timed > 0).then_some(secs),
    }
}

/// The video loss term on held-out clips (first `frames` frames of each),
/// with fixed draws, averaged over chunk sizes 1..=4: the main model's
/// next-chunk validation loss.
pub fn validation_loss(model: &WanModel, run: &RunConfig, clips: &[(usize, Clip)]) -> anyhow::Result<f64> {
    let main = nf_model::sample::strip_mcp(model)?;
    let obj = Objective::new(&run.objective.without_mcp());
    let f = run.data.frames;
    let dev = main.device().clone();
    let crop = |t: &Tensor, dim: usize| -> candle_core::Result<Tensor> { t.narrow(dim, 0, f)?.unsqueeze(0) };
    let mut lat = vec![];
    let mut txt = vec![];
    let mut act = vec![];
    for (_, c) in clips {
        lat.push(crop(&c.latents, 1)?);
        if let Some(t) = &c.text {
            txt.push(t.unsqueeze(0)?);
        }
        if let Some(a) = &c.actions {
            act.push(crop(a, 0)?);
        }
    }
    let batch = Batch {
        latents: Tensor::cat(&lat, 0)?.to_device(&dev)?,
        text: (main.cfg.has_text() && !txt.is_empty())
            .then(|| Tensor::cat(&txt, 0).and_then(|t| t.to_device(&dev)))
            .transpose()?,
        actions: (main.cfg.has_actions() && !act.is_empty())
            .then(|| Tensor::cat(&act, 0).and_then(|t| t.to_device(&dev)))
            .transpose()?,
    };
    let dims = batch.dims(&main.cfg)?;
    let mut total = 0.0;
    let ms: Vec<usize> = (run.objective.chunk_size_min..=run.objective.chunk_size_max).collect();
    for &m in &ms {
        let mut d = obj.sample_draws(&main, &dims, 0x5eed, 0, 0)?;
        d.chunk_size = m;
        d.window = run.objective.window_max;
        d.history = None;
        total += obj.forward_train(&main, &batch, &d)?.values()?.video;
    }
    Ok(total / ms.len() as f64)
}

/// Reference rollout errors of trivial predictors on the held-out clips:
/// repeating the last context frame, and predicting zeros, over the same
/// generated frames as the rollout evaluation.
pub fn reference_mse(c: &StudyConfig, clips: &[(usize, Clip)]) -> anyhow::Result<(f64, f64)> {
    let m = c.rollout.chunk_size;
    let ctx = c.rollout.context_chunks * m;
    let gen = c.rollout.chunks * m;
    let (mut copy, mut zero, mut n) = (0.0, 0.0, 0usize);
    for (_, clip) in clips {
        let f = clip.latents.dim(1)?;
        if f < ctx + gen {
            continue;
        }
        let truth = clip.latents.narrow(1, ctx, gen)?; // (C, gen, H, W)
        let last = clip.latents.narrow(1, ctx - 1, 1)?.broadcast_as(truth.shape())?;
        copy += (&truth - &last)?.sqr()?.mean_all()?.to_scalar::<f32>()? as f64;
        zero += truth.sqr()?.mean_all()?.to_scalar::<f32>()? as f64;
        n += 1;
    }
    if n == 0 {
        bail!("no held-out clip has {} frames for the reference", ctx + gen);
    }
    Ok((copy / n as f64, zero / n as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A step logged twice (a call cut between the step and its checkpoint,
    /// then resumed) counts once, as its last row; MCP depths count only
    /// where active; steps outside (from, to] are left out.
    #[test]
    fn a_segment_counts_each_step_once() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("metrics.jsonl");
        let row = |step: u64, video: f64, secs: f64, active: bool| {
            serde_json::json!({"step": step, "step_seconds": secs,
                "losses": {"video": video, "mcp": [2.0 * video, 3.0], "mcp_active": [true, active]}})
            .to_string()
        };
        let lines = [
            row(1, 9.0, 9.0, true), // before the segment
            row(2, 1.0, 0.5, true),
            row(3, 5.0, 0.7, false),  // cut here...
            row(3, 3.0, 0.25, false), // ...and run again
            row(4, 2.0, 0.25, true),
            row(5, 9.0, 9.0, true), // after it
        ];
        std::fs::write(&p, lines.join("\n") + "\n").unwrap();
        let s = segment(&p, 1, 4);
        assert_eq!(s.video, Some(2.0), "(1 + 3 + 2) / 3");
        assert_eq!(s.step_seconds, Some(1.0), "0.5 + 0.25 + 0.25");
        assert_eq!(s.mcp, vec![Some(4.0), Some(3.0)], "depth 1: (2 + 6 + 4) / 3; depth 2 active at steps 2 and 4");
        assert_eq!(segment(&dir.path().join("none.jsonl"), 0, 4), Segment::default());
    }
}
