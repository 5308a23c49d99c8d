//! Rollout evaluation on held-out synthetic clips (`dataset synth` with
//! another seed): per-chunk MSE against the ground truth, and a physics check
//! — the abnormal ratio of PhyWorld (paper §4, Table "PhyWorld"), on latents.
//!
//! ```text
//! worker rollout-eval --config configs/tiny-cpu.toml --checkpoint runs/tiny-cpu/checkpoints \
//!     --data data/heldout --clips 16 --mode both --json eval.json --png eval.png
//! ```
//!
//! **Physics check.** Object j is the Gaussian blob of latent channel j; its
//! centre per frame is recovered with `nf_dataset::physics::extract_positions`
//! and the scenario's law (constant velocity, parabola under the set's
//! gravity, piecewise-linear elastic collisions / pushes) is fitted with
//! `physics::fit_law` over the whole rollout video (context + generated, so
//! a jump at the seam counts). The ground truth's same frames are fitted
//! too. A rollout is **abnormal** when its RMS distance from the fitted law
//! exceeds the ground truth's own RMS residual by more than `tolerance_cells`
//! (default [`DEFAULT_TOLERANCE_CELLS`]); the ground truth's abnormal ratio —
//! its RMS residual itself above the tolerance — is reported as the floor
//! (what extraction and fitting alone produce).
//!
//! The library entry [`rollout_eval`] takes a model in memory, so a
//! convergence study can call it every N training steps.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Tensor};
use nf_dataset::physics::{extract_positions, fit_law, LawParams};
use nf_dataset::synth::{Scenario, SynthConfig};
use nf_dataset::Clip;
use nf_model::sample::{Mode, PassCounts, SampleConfig};
use nf_model::WanModel;
use serde::{Deserialize, Serialize};

use crate::tools::generate::{add_counts, generate_batch, GenerateError};

/// Default tolerance of the abnormal test, latent cells of RMS law deviation
/// beyond the ground truth's own. The law fits of nf-dataset are calibrated so
/// that every ground-truth synthetic clip fits within 0.08 cells RMS, while
/// objects jittered by 0.4 cells (std) exceed 0.25: a quarter cell sits above
/// the ground truth's extraction noise and below visible unphysical motion.
pub const DEFAULT_TOLERANCE_CELLS: f64 = 0.25;

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub sample: SampleConfig,
    /// Context chunks c0 (the clip's first c0·M frames, clean).
    pub context_chunks: usize,
    /// Chunks generated per clip; None = as many whole chunks as the clip holds after the context.
    pub chunks: Option<usize>,
    /// The synthetic set's settings (grid, duration, gravity, objects) for
    /// the law constants; None = the defaults with the clip's grid and fps and
    /// a duration of F/fps.
    pub synth: Option<SynthConfig>,
    /// Objects per clip; None = `synth.objects` (2 by default).
    pub objects: Option<usize>,
    pub tolerance_cells: f64,
    /// Rollout videos to keep for figures.
    pub keep_videos: usize,
    /// Clips rolled out together (consecutive clips of one shape; the same
    /// noise per clip as one at a time, so the same rollouts up to the float
    /// rounding of batched matrix products).
    pub batch: usize,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            sample: SampleConfig::default(),
            context_chunks: 1,
            chunks: None,
            synth: None,
            objects: None,
            tolerance_cells: DEFAULT_TOLERANCE_CELLS,
            keep_videos: 1,
            batch: 16,
        }
    }
}

/// The law fit of one rollout and of its ground truth.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LawCheck {
    pub scenario: Scenario,
    /// RMS / max distance from the fitted law, cells.
    pub rms_cells: f64,
    pub max_cells: f64,
    pub gt_rms_cells: f64,
    pub gt_max_cells: f64,
    pub abnormal: bool,
    pub gt_abnormal: bool,
}

/// One clip's result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClipResult {
    pub clip_id: String,
    /// MSE against the ground truth per generated chunk.
    pub mse_per_chunk: Vec<f64>,
    /// Mean distance between recovered object centres of rollout and ground
    /// truth over the generated frames, cells.
    pub position_error_cells: f64,
    /// None when the clip id names no synthetic scenario.
    pub law: Option<LawCheck>,
}

/// Abnormal counts of one scenario.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ScenarioStats {
    pub checked: usize,
    pub abnormal: usize,
    pub gt_abnormal: usize,
}

/// The physics check over all clips.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PhysicsSummary {
    /// The abnormal rule, in words.
    pub rule: String,
    pub tolerance_cells: f64,
    /// Clips with a known scenario.
    pub checked: usize,
    pub abnormal: usize,
    pub abnormal_ratio: Option<f64>,
    pub gt_abnormal: usize,
    /// The floor: ground-truth clips whose own residual exceeds the tolerance.
    pub gt_abnormal_ratio: Option<f64>,
    pub mean_rms_cells: Option<f64>,
    pub mean_gt_rms_cells: Option<f64>,
    pub by_scenario: BTreeMap<String, ScenarioStats>,
}

/// Everything `rollout_eval` measured (the JSON of `worker rollout-eval`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RolloutReport {
    pub mode: Mode,
    pub chunk_size: usize,
    pub steps: usize,
    pub window: usize,
    pub cfg_scale: Option<f64>,
    pub seed: u64,
    pub context_chunks: usize,
    pub clips: usize,
    /// Mean over clips and generated chunks.
    pub mse_mean: f64,
    /// Mean over clips, per generated chunk index (clips with fewer chunks drop out).
    pub mse_per_chunk: Vec<f64>,
    pub position_error_cells: f64,
    pub physics: PhysicsSummary,
    pub counts: PassCounts,
    /// Generation time (model passes only), s.
    pub seconds: f64,
    pub chunks_per_second: f64,
    pub per_clip: Vec<ClipResult>,
}

/// A rollout kept for a figure: ground truth and rollout over the same frames.
#[derive(Clone, Debug)]
pub struct RolloutVideo {
    pub clip_id: String,
    /// `(C, F, H, W)`.
    pub truth: Tensor,
    /// `(C, F, H, W)`: the context frames, then the generated ones.
    pub rollout: Tensor,
    pub context_frames: usize,
}

fn mean(xs: impl IntoIterator<Item = f64>) -> Option<f64> {
    let (s, n) = xs.into_iter().fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    (n > 0).then(|| s / n as f64)
}

/// The law constants of the set `clip` comes from.
fn law_params(opts: &EvalOptions, clip: &Clip) -> (LawParams, usize) {
    let (c, f, h, w) = clip.latents.dims4().unwrap_or((1, 1, 1, 1));
    let synth = match &opts.synth {
        Some(s) => SynthConfig { height: h, width: w, fps: clip.fps, ..s.clone() },
        None => SynthConfig {
            height: h,
            width: w,
            fps: clip.fps,
            duration_s: f as f32 / clip.fps,
            channels: c,
            ..SynthConfig::default()
        },
    };
    let objects = opts.objects.unwrap_or(synth.objects).clamp(1, c);
    (LawParams::for_synth(&synth), objects)
}

/// Rolls out every clip and measures it; see the module doc.
pub fn rollout_eval(
    model: &WanModel,
    clips: &[(usize, Clip)],
    opts: &EvalOptions,
) -> Result<RolloutReport, GenerateError> {
    Ok(rollout_eval_keep(model, clips, opts)?.0)
}

/// [`rollout_eval`], also returning the first `opts.keep_videos` rollouts.
pub fn rollout_eval_keep(
    model: &WanModel,
    clips: &[(usize, Clip)],
    opts: &EvalOptions,
) -> Result<(RolloutReport, Vec<RolloutVideo>), GenerateError> {
    let sc = &opts.sample;
    sc.validate(&model.cfg)?;
    if clips.is_empty() {
        return Err(GenerateError::Data("no clips to evaluate".into()));
    }
    if !(opts.tolerance_cells.is_finite() && opts.tolerance_cells >= 0.0) {
        return Err(GenerateError::Usage(format!(
            "tolerance {} cells must be a non-negative number",
            opts.tolerance_cells
        )));
    }
    if opts.batch == 0 {
        return Err(GenerateError::Usage("batch 0: a rollout batch holds at least one clip".into()));
    }
    let m = sc.chunk_size;
    let fc = opts.context_chunks * m;
    let tol = opts.tolerance_cells;
    let mut per_clip = Vec::with_capacity(clips.len());
    let mut videos = Vec::new();
    let mut counts = PassCounts::default();
    let mut seconds = 0.0;
    let mut chunks_done = 0;
    // chunks per clip (checked before any rollout), then batches of
    // consecutive clips of one shape and chunk count
    let mut ks = Vec::with_capacity(clips.len());
    for (_, clip) in clips {
        let f = clip.latents.dims4()?.1;
        let fit_chunks = f.saturating_sub(fc) / m;
        let k = opts.chunks.unwrap_or(fit_chunks);
        if k == 0 || k > fit_chunks {
            return Err(GenerateError::Usage(format!(
                "clip {}: {f} latent frames hold {fit_chunks} chunks of M = {m} after {} context chunks; {k} asked for (need at least 1)",
                clip.clip_id, opts.context_chunks
            )));
        }
        ks.push(k);
    }
    let shape = |c: &Clip| {
        (
            c.latents.dims().to_vec(),
            c.text.as_ref().map(|t| t.dims().to_vec()),
            c.actions.as_ref().map(|a| a.dims().to_vec()),
        )
    };
    let mut gens = Vec::with_capacity(clips.len());
    let mut start = 0;
    while start < clips.len() {
        let mut end = start + 1;
        while end < clips.len()
            && end - start < opts.batch
            && clips[end].0 == clips[start].0 + (end - start)
            && ks[end] == ks[start]
            && shape(&clips[end].1) == shape(&clips[start].1)
        {
            end += 1;
        }
        let batch: Vec<(usize, &Clip)> = clips[start..end].iter().map(|(i, c)| (*i, c)).collect();
        // scored against the clip: its actions condition the rollout
        gens.extend(generate_batch(model, sc, &batch, opts.context_chunks, ks[start], false)?);
        start = end;
    }
    for (((_, clip), g), k) in clips.iter().zip(gens).zip(ks) {
        let (c, _, h, w) = clip.latents.dims4()?;
        add_counts(&mut counts, &g.counts);
        seconds += g.seconds;
        chunks_done += k;
        let used = fc + k * m;
        let truth = clip.latents.narrow(1, 0, used)?.to_dtype(DType::F32)?; // (C, F_used, H, W)
        let rollout = Tensor::cat(&[&g.context, &g.generated], 1)?; // (C, F_used, H, W)
        let mse_per_chunk = (0..k)
            .map(|j| {
                let a = g.generated.narrow(1, j * m, m)?;
                let b = truth.narrow(1, fc + j * m, m)?;
                (a - b)?.sqr()?.mean_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()
            })
            .collect::<candle_core::Result<Vec<f64>>>()?;

        let (params, objects) = law_params(opts, clip);
        let flat = |t: &Tensor| t.flatten_all().and_then(|t| t.to_vec1::<f32>());
        let pos = extract_positions(&flat(&rollout)?, c, used, h, w, objects);
        let gt_pos = extract_positions(&flat(&truth)?, c, used, h, w, objects);
        let position_error_cells = mean((fc..used).flat_map(|fr| (0..objects).map(move |j| (fr, j))).map(|(fr, j)| {
            let (a, b) = (pos[fr][j], gt_pos[fr][j]);
            ((a[0] - b[0]) as f64).hypot((a[1] - b[1]) as f64)
        }))
        .unwrap_or(0.0);
        let law = Scenario::from_clip_id(&clip.clip_id).map(|s| {
            let fit = fit_law(s, &pos, clip.fps, &params);
            let gt = fit_law(s, &gt_pos, clip.fps, &params);
            LawCheck {
                scenario: s,
                rms_cells: fit.rms as f64,
                max_cells: fit.max as f64,
                gt_rms_cells: gt.rms as f64,
                gt_max_cells: gt.max as f64,
                abnormal: fit.rms as f64 > gt.rms as f64 + tol,
                gt_abnormal: gt.rms as f64 > tol,
            }
        });
        if videos.len() < opts.keep_videos {
            videos.push(RolloutVideo { clip_id: clip.clip_id.clone(), truth, rollout, context_frames: fc });
        }
        per_clip.push(ClipResult { clip_id: clip.clip_id.clone(), mse_per_chunk, position_error_cells, law });
    }

    let longest = per_clip.iter().map(|c| c.mse_per_chunk.len()).max().unwrap_or(0);
    let mse_per_chunk: Vec<f64> = (0..longest)
        .map(|j| mean(per_clip.iter().filter_map(|c| c.mse_per_chunk.get(j).copied())).unwrap_or(0.0))
        .collect();
    let laws: Vec<&LawCheck> = per_clip.iter().filter_map(|c| c.law.as_ref()).collect();
    let mut by_scenario: BTreeMap<String, ScenarioStats> = BTreeMap::new();
    for l in &laws {
        let s = by_scenario.entry(l.scenario.name().to_string()).or_default();
        s.checked += 1;
        s.abnormal += l.abnormal as usize;
        s.gt_abnormal += l.gt_abnormal as usize;
    }
    let checked = laws.len();
    let abnormal = laws.iter().filter(|l| l.abnormal).count();
    let gt_abnormal = laws.iter().filter(|l| l.gt_abnormal).count();
    let ratio = |n: usize| (checked > 0).then(|| n as f64 / checked as f64);
    let physics = PhysicsSummary {
        rule: format!(
            "abnormal: the rollout's RMS distance from its scenario's fitted law (over context + generated frames) \
             exceeds the ground truth's own RMS residual by more than {tol} cells; ground-truth floor: its own residual above {tol} cells"
        ),
        tolerance_cells: tol,
        checked,
        abnormal,
        abnormal_ratio: ratio(abnormal),
        gt_abnormal,
        gt_abnormal_ratio: ratio(gt_abnormal),
        mean_rms_cells: mean(laws.iter().map(|l| l.rms_cells)),
        mean_gt_rms_cells: mean(laws.iter().map(|l| l.gt_rms_cells)),
        by_scenario,
    };
    let report = RolloutReport {
        mode: sc.mode,
        chunk_size: m,
        steps: sc.steps,
        window: sc.window,
        cfg_scale: sc.cfg_scale,
        seed: sc.seed,
        context_chunks: opts.context_chunks,
        clips: per_clip.len(),
        mse_mean: mean(per_clip.iter().flat_map(|c| c.mse_per_chunk.iter().copied())).unwrap_or(0.0),
        mse_per_chunk,
        position_error_cells: mean(per_clip.iter().map(|c| c.position_error_cells)).unwrap_or(0.0),
        physics,
        counts,
        seconds,
        chunks_per_second: chunks_done as f64 / seconds.max(1e-9),
        per_clip,
    };
    Ok((report, videos))
}

// ---------------------------------------------------------------- figure

/// Pixels per latent cell, and gaps (px) between frames / rows / groups.
const CELL_PX: u32 = 6;
const FRAME_GAP: u32 = 2;
/// The seam between context and generated frames.
const SEAM_GAP: u32 = 8;
const ROW_GAP: u32 = 4;
const GROUP_GAP: u32 = 12;

/// Heat colour of `t` in [-1, 1]: black → red → yellow → white above 0, dark blue below.
fn heat(t: f32) -> plotters::style::RGBColor {
    use plotters::style::RGBColor;
    if t < 0.0 {
        let u = (-t).min(1.0);
        return RGBColor(0, (40.0 * u) as u8, (160.0 * u) as u8);
    }
    let u = t.min(1.0);
    let r = (3.0 * u).min(1.0);
    let g = (3.0 * u - 1.0).clamp(0.0, 1.0);
    let b = (3.0 * u - 2.0).clamp(0.0, 1.0);
    RGBColor((255.0 * r) as u8, (255.0 * g) as u8, (255.0 * b) as u8)
}

/// A PNG of rollouts beside their ground truth: for each object channel a
/// group of rows — ground truth, then each rollout (e.g. standard, parallel)
/// — with one column per frame (channel heatmap, scaled by the ground
/// truth's max |value| in that channel) and a wide seam after the context.
/// No text (no font dependencies): the row order is the legend.
pub fn write_png(
    path: &Path,
    truth: &Tensor,
    rollouts: &[&Tensor],
    context_frames: usize,
    channels: usize,
) -> Result<(), GenerateError> {
    use plotters::prelude::*;
    let err = |m: String| GenerateError::Output { path: path.to_path_buf(), msg: m };
    let (c, f, h, w) = truth.dims4()?;
    let channels = channels.clamp(1, c);
    let rows = 1 + rollouts.len();
    let frame_w = w as u32 * CELL_PX;
    let frame_h = h as u32 * CELL_PX;
    let width = f as u32 * (frame_w + FRAME_GAP) + SEAM_GAP + FRAME_GAP;
    let height = channels as u32 * (rows as u32 * (frame_h + ROW_GAP) + GROUP_GAP) + GROUP_GAP;
    let data: Vec<Vec<f32>> = std::iter::once(truth)
        .chain(rollouts.iter().copied())
        .map(|t| t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>())
        .collect::<candle_core::Result<_>>()?;
    for (i, r) in rollouts.iter().enumerate() {
        if r.dims() != truth.dims() {
            return Err(err(format!("rollout {i} has shape {:?}, the ground truth {:?}", r.dims(), truth.dims())));
        }
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| err(e.to_string()))?;
    }
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&RGBColor(128, 128, 128)).map_err(|e| err(e.to_string()))?;
    for ch in 0..channels {
        let plane = |v: &[f32], fr: usize| v[(ch * f + fr) * h * w..(ch * f + fr + 1) * h * w].to_vec();
        let scale = (0..f).flat_map(|fr| plane(&data[0], fr)).fold(1e-6f32, |m, x| m.max(x.abs()));
        let y0 = GROUP_GAP + ch as u32 * (rows as u32 * (frame_h + ROW_GAP) + GROUP_GAP);
        for (row, v) in data.iter().enumerate() {
            let y = y0 + row as u32 * (frame_h + ROW_GAP);
            for fr in 0..f {
                let x = FRAME_GAP + fr as u32 * (frame_w + FRAME_GAP) + if fr >= context_frames { SEAM_GAP } else { 0 };
                for (i, val) in plane(v, fr).iter().enumerate() {
                    let (cy, cx) = ((i / w) as u32, (i % w) as u32);
                    let (px, py) = ((x + cx * CELL_PX) as i32, (y + cy * CELL_PX) as i32);
                    root.draw(&Rectangle::new(
                        [(px, py), (px + CELL_PX as i32, py + CELL_PX as i32)],
                        heat(val / scale).filled(),
                    ))
                    .map_err(|e| err(e.to_string()))?;
                }
            }
        }
        // a white bar marks the seam between context and generated frames
        let sx = (FRAME_GAP + context_frames as u32 * (frame_w + FRAME_GAP) + SEAM_GAP / 2 - 1) as i32;
        let bottom = (y0 + rows as u32 * (frame_h + ROW_GAP)) as i32;
        root.draw(&Rectangle::new([(sx, y0 as i32), (sx + 1, bottom)], WHITE.filled()))
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))?;
    Ok(())
}

// ---------------------------------------------------------------- command

/// `--mode` of `rollout-eval`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum EvalMode {
    Standard,
    Parallel,
    /// Both modes on the same clips and noise, with their gap.
    Both,
}

/// The rollout-quality gap between the two modes (parallel − standard).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModeGap {
    pub mse_mean: f64,
    pub position_error_cells: f64,
    pub abnormal_ratio: Option<f64>,
    /// Chunks per second, parallel / standard.
    pub speedup: f64,
}

/// The JSON of `rollout-eval --mode both`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BothReport {
    pub standard: RolloutReport,
    pub parallel: RolloutReport,
    pub gap: ModeGap,
}

impl BothReport {
    pub fn new(standard: RolloutReport, parallel: RolloutReport) -> Self {
        let gap = ModeGap {
            mse_mean: parallel.mse_mean - standard.mse_mean,
            position_error_cells: parallel.position_error_cells - standard.position_error_cells,
            abnormal_ratio: parallel.physics.abnormal_ratio.zip(standard.physics.abnormal_ratio).map(|(p, s)| p - s),
            speedup: parallel.chunks_per_second / standard.chunks_per_second.max(1e-12),
        };
        Self { standard, parallel, gap }
    }
}

/// What `worker rollout-eval` is asked, beside the run config.
#[derive(clap::Args, Clone, Debug)]
pub struct RolloutEvalArgs {
    #[arg(long)]
    pub checkpoint: String,
    /// Held-out clips (e.g. `dataset synth --seed 7`); default: the config's data.urls.
    #[arg(long)]
    pub data: Vec<String>,
    /// Clips to evaluate (the first n, dataset order).
    #[arg(long, default_value_t = 16)]
    pub clips: usize,
    #[command(flatten)]
    pub rollout: crate::tools::generate::RolloutArgs,
    /// Chunks per clip (default: every whole chunk after the context).
    #[arg(long)]
    pub chunks: Option<usize>,
    /// Clips rolled out together in one batch (the same noise per clip as
    /// one at a time; on a GPU a batch costs about what one clip does).
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    #[arg(long, value_enum, default_value = "standard")]
    pub mode: EvalMode,
    /// Abnormal when the rollout's law-fit RMS exceeds the ground truth's by more than this, cells.
    #[arg(long, default_value_t = DEFAULT_TOLERANCE_CELLS)]
    pub tolerance: f64,
    #[arg(long)]
    pub json: PathBuf,
    #[arg(long)]
    pub png: Option<PathBuf>,
}

/// `worker rollout-eval`: evaluates `args.clips` clips of the data in
/// `args.mode`, writes the JSON report and the PNG of the first clip;
/// returns the JSON.
pub fn run(run: &crate::RunConfig, args: &RolloutEvalArgs) -> Result<String, GenerateError> {
    let RolloutEvalArgs { checkpoint, clips, rollout, chunks, mode, tolerance, .. } = args;
    let (clips, chunks, mode, tolerance_cells) = (*clips, *chunks, *mode, *tolerance);
    let (json, png) = (args.json.as_path(), args.png.as_deref());
    let data = if args.data.is_empty() { &run.data.urls } else { &args.data };
    let modes: Vec<Mode> = match mode {
        EvalMode::Standard => vec![Mode::Standard],
        EvalMode::Parallel => vec![Mode::Parallel],
        EvalMode::Both => vec![Mode::Standard, Mode::Parallel],
    };
    for &m in &modes {
        rollout.sample_config(run, m).validate(&run.model)?;
    }
    let data = crate::tools::generate::read_clips(data, None, Some(clips))?;
    let mut reports = Vec::new();
    let mut videos: Vec<RolloutVideo> = Vec::new();
    for &m in &modes {
        let (model, path) = crate::tools::generate::load_model(run, checkpoint, m)?;
        tracing::info!("evaluating {} clips in {} mode with {}", data.len(), m.name(), path.display());
        let opts = EvalOptions {
            sample: rollout.sample_config(run, m),
            context_chunks: rollout.context_chunks,
            chunks,
            synth: run.synth.clone(),
            objects: None,
            tolerance_cells,
            keep_videos: 1,
            batch: args.batch,
        };
        let (report, v) = rollout_eval_keep(&model, &data, &opts)?;
        reports.push(report);
        videos.extend(v);
    }
    if let (Some(png), Some(first)) = (png, videos.first()) {
        let objects = run.synth.as_ref().map_or(SynthConfig::default().objects, |s| s.objects);
        let rolls: Vec<&Tensor> = videos.iter().map(|v| &v.rollout).collect();
        write_png(png, &first.truth, &rolls, first.context_frames, objects)?;
    }
    let text = if reports.len() == 2 {
        let p = reports.pop().expect("two reports");
        let s = reports.pop().expect("two reports");
        serde_json::to_string_pretty(&BothReport::new(s, p))
    } else {
        serde_json::to_string_pretty(&reports[0])
    }
    .expect("report serialises");
    if let Some(parent) = json.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .map_err(|e| GenerateError::Output { path: json.to_path_buf(), msg: e.to_string() })?;
    }
    std::fs::write(json, &text).map_err(|e| GenerateError::Output { path: json.to_path_buf(), msg: e.to_string() })?;
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use nf_dataset::synth::write_synth;

    #[test]
    fn report_covers_every_chunk_and_the_truth_is_normal() {
        let tmp = tempfile::tempdir().unwrap();
        let synth =
            SynthConfig { clips: 4, fps: 25.0, duration_s: 0.64, height: 8, width: 8, seed: 9, ..Default::default() };
        write_synth(tmp.path(), &synth).unwrap();
        let clips = crate::tools::generate::read_clips(&[tmp.path().display().to_string()], None, None).unwrap();
        let model = WanModel::init(&nf_model::ModelConfig::tiny(), 0, DType::F32, &Device::Cpu).unwrap();
        let opts = EvalOptions {
            sample: SampleConfig { steps: 2, mode: Mode::Parallel, ..SampleConfig::default() },
            context_chunks: 2,
            synth: Some(synth),
            keep_videos: 2,
            ..EvalOptions::default()
        };
        let (r, videos) = rollout_eval_keep(&model, &clips, &opts).unwrap();
        assert_eq!(r.clips, 4);
        assert_eq!(r.mse_per_chunk.len(), 6, "16 frames, 2 context chunks of 2: 6 generated chunks");
        assert!(r.mse_mean.is_finite() && r.mse_mean > 0.0);
        assert_eq!(r.counts.trajectories, 4 * 3);
        // all four scenarios are known from the clip ids; the ground truth fits its law
        assert_eq!(r.physics.checked, 4);
        assert_eq!(r.physics.by_scenario.len(), 4);
        assert_eq!(r.physics.gt_abnormal_ratio, Some(0.0));
        assert!(r.physics.mean_gt_rms_cells.unwrap() < 0.1, "{:?}", r.physics);
        // an untrained model does not move blobs lawfully
        assert!(r.physics.abnormal_ratio.unwrap() > 0.5, "{:?}", r.physics);
        assert_eq!(videos.len(), 2);
        assert_eq!(videos[0].rollout.dims(), &[4, 16, 8, 8]);
        let json = serde_json::to_string(&r).unwrap();
        let back = serde_json::from_str::<RolloutReport>(&json).unwrap();
        assert_eq!((back.clips, back.physics.abnormal, back.mse_per_chunk.len()), (r.clips, r.physics.abnormal, 6));

        let png = tmp.path().join("fig/rollout.png");
        write_png(&png, &videos[0].truth, &[&videos[0].rollout, &videos[0].truth], 4, 2).unwrap();
        let bytes = std::fs::read(&png).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }

    /// Clips rolled out in batches get the rollouts they get one at a time
    /// (each clip's noise is keyed by its index, whatever the batch), also
    /// where the indices skip (a batch then breaks at the gap).
    #[test]
    fn batched_rollouts_equal_one_clip_at_a_time() {
        let tmp = tempfile::tempdir().unwrap();
        let synth =
            SynthConfig { clips: 6, fps: 25.0, duration_s: 0.64, height: 8, width: 8, seed: 4, ..Default::default() };
        write_synth(tmp.path(), &synth).unwrap();
        let mut clips = crate::tools::generate::read_clips(&[tmp.path().display().to_string()], None, None).unwrap();
        clips.remove(2); // indices 0, 1, 3, 4, 5
        let model = WanModel::init(&nf_model::ModelConfig::tiny(), 3, DType::F32, &Device::Cpu).unwrap();
        let opts = |batch| EvalOptions {
            sample: SampleConfig { steps: 2, ..SampleConfig::default() },
            chunks: Some(3),
            synth: Some(synth.clone()),
            keep_videos: 5,
            batch,
            ..EvalOptions::default()
        };
        let (one, v1) = rollout_eval_keep(&model, &clips, &opts(1)).unwrap();
        for batch in [2, 16] {
            let (many, vb) = rollout_eval_keep(&model, &clips, &opts(batch)).unwrap();
            assert_eq!(many.counts, one.counts, "batch {batch}: every clip's passes are counted");
            for (a, b) in v1.iter().zip(&vb) {
                assert_eq!(a.clip_id, b.clip_id);
                let d =
                    (&a.rollout - &b.rollout).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
                assert!(d < 1e-4, "batch {batch}, clip {}: rollouts differ by {d}", a.clip_id);
            }
            assert!((many.mse_mean - one.mse_mean).abs() < 1e-6 * one.mse_mean.max(1.0), "batch {batch}");
        }
        // a different seed changes the rollouts (the comparison can fail)
        let other = SampleConfig { seed: 99, ..opts(16).sample };
        let (_, vo) = rollout_eval_keep(&model, &clips, &EvalOptions { sample: other, ..opts(16) }).unwrap();
        let d =
            (&v1[0].rollout - &vo[0].rollout).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d > 1e-3, "another seed gave the same rollout ({d})");
        let e = rollout_eval(&model, &clips, &opts(0)).unwrap_err().to_string();
        assert!(e.contains("batch 0"), "{e}");
    }

    #[test]
    fn asking_for_more_chunks_than_the_clip_holds_is_an_error() {
        let tmp = tempfile::tempdir().unwrap();
        let synth = SynthConfig { clips: 1, fps: 25.0, duration_s: 0.64, height: 8, width: 8, ..Default::default() };
        write_synth(tmp.path(), &synth).unwrap();
        let clips = crate::tools::generate::read_clips(&[tmp.path().display().to_string()], None, None).unwrap();
        let model = WanModel::init(&nf_model::ModelConfig::tiny(), 0, DType::F32, &Device::Cpu).unwrap();
        let opts = EvalOptions { chunks: Some(8), ..EvalOptions::default() };
        let e = rollout_eval(&model, &clips, &opts).unwrap_err().to_string();
        assert!(e.contains("hold 7 chunks") && e.contains("8 asked"), "{e}");
    }
}
