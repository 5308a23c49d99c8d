//! `coordinator study --config configs/study.toml`: the paper's central
//! claim measured with this system — Next Forcing (MCP on) against the
//! teacher-forcing baseline (MCP off), from the same initial weights, data
//! and seed, at several frame rates of the synthetic physics set.
//!
//! For every (fps, method, seed) the run trains in segments of
//! `eval_every` steps (each segment resumes the previous one's checkpoint,
//! so the run is the same as one straight run), and after each segment the
//! model is evaluated on held-out clips (another synth seed):
//! - main-chunk validation loss: the video loss term with fixed draws,
//!   averaged over chunk sizes 1..=4;
//! - autoregressive rollout MSE over K chunks (standard mode, KV cache);
//! - the physics abnormal ratio of the rollouts (`nf_worker::tools::eval`).
//!
//! With a `[pretrain]` section the study follows the paper's protocol:
//! stage 1 pretrains one backbone with teacher forcing (MCP off) on the
//! training sets of every frame rate mixed; stage 2 post-trains each arm
//! from that checkpoint (`init.from`, the MCP blocks copied from its last
//! blocks), with the same steps and data order. `temporal_compression`
//! reads `fps` as video rates and samples the latents at fps / compression
//! (Wan's VAE: 4).
//!
//! Results go to `<out_dir>/results.jsonl` (one line per evaluation; the
//! study resumes where it stopped), `summary.md` and PNG curves.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use nf_dataset::synth::SynthConfig;
use nf_dataset::Clip;
use nf_model::WanModel;
use nf_worker::config::DeviceKind;
use nf_worker::tools::eval::{rollout_eval, EvalOptions};
use nf_worker::{RunConfig, TrainError};
use serde::{Deserialize, Serialize};

mod measure;
mod summary;
pub use measure::{reference_mse, segment, validation_loss, Segment};
pub use summary::summarize;

/// One arm of the study: overrides on top of the base config.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Method {
    pub name: String,
    #[serde(default)]
    pub set: Vec<String>,
}

/// What the rollout evaluation does.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct RolloutSettings {
    /// Held-out clips evaluated.
    pub clips: usize,
    /// Clean context chunks.
    pub context_chunks: usize,
    /// Chunks generated per clip (K).
    pub chunks: usize,
    /// Chunk size M of the rollout.
    pub chunk_size: usize,
    /// Euler steps per chunk.
    pub steps: usize,
    /// Clips rolled out together (the same rollouts as one at a time, up to
    /// float rounding: `EvalOptions::batch`).
    pub batch: usize,
}

impl Default for RolloutSettings {
    fn default() -> Self {
        Self { clips: 16, context_chunks: 1, chunks: 3, chunk_size: 2, steps: 8, batch: 16 }
    }
}

/// Which part of the study one invocation runs (`coordinator study
/// --fps/--method/--seed/--pretrain-only`): several processes with disjoint
/// selections can share one GPU and one `out_dir` (each result is appended
/// as one write; the data sets and the backbone must be made first, by
/// `--prepare`).
#[derive(Clone, Debug, Default)]
pub struct Selection {
    /// Empty: every one.
    pub fps: Vec<f32>,
    pub methods: Vec<String>,
    pub seeds: Vec<u64>,
    /// Only generate every frame rate's sets and pretrain the backbone (if
    /// the study has a `[pretrain]` section), then stop.
    pub prepare: bool,
}

impl Selection {
    /// Refuses a value the study does not have, naming the ones it has.
    pub fn check(&self, c: &StudyConfig) -> anyhow::Result<()> {
        if let Some(f) = self.fps.iter().find(|f| !c.fps.contains(f)) {
            bail!("study: --fps {f} is not one of the study's frame rates {:?}", c.fps);
        }
        let names: Vec<&str> = c.method.iter().map(|m| m.name.as_str()).collect();
        if let Some(m) = self.methods.iter().find(|m| !names.contains(&m.as_str())) {
            bail!("study: --method {m} is not one of the study's methods {names:?}");
        }
        if let Some(s) = self.seeds.iter().find(|s| !c.seeds.contains(s)) {
            bail!("study: --seed {s} is not one of the study's seeds {:?}", c.seeds);
        }
        Ok(())
    }

    fn has<T: PartialEq>(v: &[T], x: &T) -> bool {
        v.is_empty() || v.contains(x)
    }
}

/// Stage 1 of the protocol: one backbone pretrained before every arm.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Pretrain {
    pub steps: u64,
    /// Overrides of the pretraining run after the study's own (teacher
    /// forcing: `model.mcp.depths=0`, `objective.mcp_loss_weights=[]`).
    #[serde(default)]
    pub set: Vec<String>,
    /// Its seed (init, data order, noise).
    #[serde(default)]
    pub seed: u64,
}

/// `configs/study.toml`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct StudyConfig {
    /// Run config every run starts from (relative to the study file).
    pub base: PathBuf,
    /// Overrides for every run, applied after the base file.
    #[serde(default)]
    pub set: Vec<String>,
    /// Frame rates (latent frames per second) of the synthetic set.
    pub fps: Vec<f32>,
    /// Training seeds (init, data order, noise): the spread of each point.
    pub seeds: Vec<u64>,
    /// Steps per run, and the evaluation period.
    pub steps: u64,
    pub eval_every: u64,
    /// Ranks (threads) per run.
    #[serde(default = "one")]
    pub world: usize,
    /// Output directory (data, runs, results).
    pub out_dir: PathBuf,
    /// The training set's settings (`fps` is set per point; the physical
    /// duration stays, so a higher fps samples the same motion more densely).
    pub synth: SynthConfig,
    /// Seed of the held-out set (the training set uses `synth.seed`).
    pub heldout_seed: u64,
    #[serde(default)]
    pub rollout: RolloutSettings,
    /// The arms; by default the baseline and Next Forcing.
    pub method: Vec<Method>,
    /// Stage 1 (see the module doc); None = every arm trains from scratch.
    #[serde(default)]
    pub pretrain: Option<Pretrain>,
    /// Video frames per latent frame: `fps` are video rates, the latents
    /// are sampled at fps / this (1 = `fps` are latent rates).
    #[serde(default = "one_u32")]
    pub temporal_compression: u32,
}

fn one_u32() -> u32 {
    1
}

fn one() -> usize {
    1
}

/// One evaluation.
#[derive(Clone, Debug, Deserialize, Serialize)]
pub struct EvalRecord {
    pub fps: f32,
    pub method: String,
    pub seed: u64,
    pub step: u64,
    pub val_loss: f64,
    pub rollout_mse: f64,
    pub mse_per_chunk: Vec<f64>,
    pub abnormal_ratio: Option<f64>,
    pub gt_abnormal_ratio: Option<f64>,
    /// The wall time of the training segment that ended at `step` (its
    /// run's start, resume and checkpoint included).
    pub train_seconds: f64,
    /// The segment's steps alone (their `step_seconds` summed; None in
    /// records from before this field).
    #[serde(default)]
    pub step_seconds: Option<f64>,
    /// Loading the checkpoint and evaluating it (validation loss, rollouts).
    #[serde(default)]
    pub eval_seconds: Option<f64>,
    /// The training loss over the segment that ended at `step` (the run's
    /// metrics.jsonl): the main video term, and each MCP depth's mean over
    /// the steps it was active (None: never active, or no MCP).
    #[serde(default)]
    pub train_video: Option<f64>,
    #[serde(default)]
    pub train_mcp: Vec<Option<f64>>,
    /// The first 16 hex digits of the backbone file's SHA-256 (stage 2 runs;
    /// None without `[pretrain]`): rows recorded on other machines or cards
    /// started from the same weights only where this agrees.
    #[serde(default)]
    pub backbone: Option<String>,
    /// The device the run trained and was evaluated on ("NVIDIA H200", "cpu").
    #[serde(default)]
    pub device: Option<String>,
}

impl StudyConfig {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut c: StudyConfig = toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if c.base.is_relative() {
            let dir = path.parent().unwrap_or(Path::new("."));
            let candidate = dir.join(&c.base);
            if candidate.exists() || !c.base.exists() {
                c.base = candidate;
            }
        }
        if c.fps.is_empty() || c.seeds.is_empty() || c.method.is_empty() {
            bail!("study: fps, seeds and method must each have at least one entry");
        }
        if c.eval_every == 0 || !c.steps.is_multiple_of(c.eval_every) {
            bail!("study: steps {} must be a positive multiple of eval_every {}", c.steps, c.eval_every);
        }
        if c.temporal_compression == 0 {
            bail!("study: temporal_compression = 0 (video frames per latent frame must be at least 1)");
        }
        if c.pretrain.as_ref().is_some_and(|p| p.steps == 0) {
            bail!("study: pretrain.steps = 0 (drop the [pretrain] section to train every arm from scratch)");
        }
        Ok(c)
    }

    /// Latent frames per second of video rate `fps`.
    pub fn latent_fps(&self, fps: f32) -> f32 {
        fps / self.temporal_compression as f32
    }

    fn pretrain_dir(&self) -> PathBuf {
        self.out_dir.join("pretrain")
    }

    fn data_dir(&self, fps: f32, split: &str) -> PathBuf {
        self.out_dir.join("data").join(format!("fps{fps}-{split}"))
    }

    fn run_dir(&self, fps: f32, method: &str, seed: u64) -> PathBuf {
        self.out_dir.join(format!("fps{fps}")).join(method).join(format!("seed{seed}"))
    }
}

/// Generates (once) the training and held-out sets of one frame rate.
fn ensure_data(c: &StudyConfig, fps: f32) -> anyhow::Result<(PathBuf, PathBuf)> {
    let mut out = vec![];
    for (split, seed, clips) in [("train", c.synth.seed, c.synth.clips), ("heldout", c.heldout_seed, c.rollout.clips)] {
        let dir = c.data_dir(fps, split);
        if !dir.join("done").exists() {
            let mut s = c.synth.clone();
            s.fps = c.latent_fps(fps);
            s.seed = seed;
            s.clips = clips;
            let _ = std::fs::remove_dir_all(&dir);
            nf_dataset::synth::write_synth(&dir, &s).with_context(|| format!("generating {}", dir.display()))?;
            std::fs::write(dir.join("done"), b"")?;
        }
        out.push(dir);
    }
    Ok((out.remove(0), out.remove(0)))
}

/// What `results.jsonl` holds: one record per (fps, method, seed, step),
/// the first where one was recorded twice; the lines that are not a record
/// (a write cut off, an edit) are counted, not dropped in silence.
#[derive(Debug, Default)]
struct Records {
    recs: Vec<EvalRecord>,
    /// 1-based numbers of the non-empty lines that did not parse.
    unreadable: Vec<usize>,
    /// Records of an evaluation already read (left out).
    duplicates: usize,
}

fn read_records(path: &Path) -> Records {
    let mut out = Records::default();
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut seen = std::collections::HashSet::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        match serde_json::from_str::<EvalRecord>(line) {
            Ok(r) => {
                if seen.insert((r.fps.to_bits(), r.method.clone(), r.seed, r.step)) {
                    out.recs.push(r);
                } else {
                    out.duplicates += 1;
                }
            }
            Err(_) => out.unreadable.push(i + 1),
        }
    }
    out
}

/// Runs (or resumes) the study's selected part, then writes the summary of
/// everything recorded.
pub fn run(c: &StudyConfig, only: &Selection) -> anyhow::Result<()> {
    only.check(c)?;
    std::fs::create_dir_all(&c.out_dir)?;
    let results = c.out_dir.join("results.jsonl");
    let done = read_records(&results).recs;
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(&results)?;
    let stop = std::sync::Arc::new(nf_worker::StopFlag::default());
    let backbone = match &c.pretrain {
        Some(p) => Some(pretrain(c, p, stop.clone())?),
        None => None,
    };
    if only.prepare {
        for &fps in &c.fps {
            ensure_data(c, fps)?;
        }
        return Ok(());
    }
    let backbone_hash = backbone.as_deref().map(file_digest).transpose()?;
    for &fps in c.fps.iter().filter(|f| Selection::has(&only.fps, f)) {
        let (train, heldout) = ensure_data(c, fps)?;
        let clips: Vec<(usize, Clip)> =
            nf_dataset::read_clips(&[heldout.display().to_string()], Some(c.rollout.clips))?
                .into_iter()
                .enumerate()
                .collect();
        for method in c.method.iter().filter(|m| Selection::has(&only.methods, &m.name)) {
            for &seed in c.seeds.iter().filter(|s| Selection::has(&only.seeds, s)) {
                let dir = c.run_dir(fps, &method.name, seed);
                for step in (c.eval_every..=c.steps).step_by(c.eval_every as usize) {
                    if done.iter().any(|r| r.fps == fps && r.method == method.name && r.seed == seed && r.step == step)
                    {
                        continue;
                    }
                    let mut set = c.set.clone();
                    set.extend(method.set.iter().cloned());
                    set.extend([
                        format!("job.seed={seed}"),
                        format!("job.steps={step}"),
                        format!("job.out_dir=\"{}\"", dir.display()),
                        format!("data.urls=[\"{}\"]", train.display()),
                        "checkpoint.every=0".into(),
                        "checkpoint.keep=1".into(),
                        "metrics.port=0".into(),
                    ]);
                    if let Some(b) = &backbone {
                        // stage 2: post-training from the backbone (a resumed segment ignores it)
                        set.push(format!("init.from=\"{}\"", b.display()));
                    }
                    let mut run = RunConfig::load(Some(&c.base), &set)?;
                    // the study's sets are generated by `ensure_data`, never by a run
                    run.synth = None;
                    let t0 = std::time::Instant::now();
                    train_run(&run, c.world, stop.clone())
                        .map_err(|e| anyhow::anyhow!("{} fps {fps} seed {seed} to step {step}: {e}", method.name))?;
                    let train_seconds = t0.elapsed().as_secs_f64();
                    let ckpt =
                        nf_worker::checkpoint::latest(&run.checkpoint_dir()).context("no checkpoint after training")?;
                    // evaluated where it trained (a GPU run's rollouts on the GPU, in its compute dtype)
                    let t_eval = std::time::Instant::now();
                    let (device, dtype) = nf_worker::tools::generate::device_and_dtype(&run)?;
                    let model = WanModel::load(&run.model, &ckpt.join("model.safetensors"), dtype, &device)?;
                    let val_loss = validation_loss(&model, &run, &clips)?;
                    let mut sample = nf_model::sample::SampleConfig::for_objective(&run.objective);
                    sample.chunk_size = c.rollout.chunk_size;
                    sample.steps = c.rollout.steps;
                    let mut synth = c.synth.clone();
                    synth.fps = c.latent_fps(fps);
                    let opts = EvalOptions {
                        sample,
                        context_chunks: c.rollout.context_chunks,
                        chunks: Some(c.rollout.chunks),
                        synth: Some(synth),
                        keep_videos: 0,
                        batch: c.rollout.batch,
                        ..Default::default()
                    };
                    let rep = rollout_eval(&model, &clips, &opts)?;
                    let seg = segment(&dir.join("metrics.jsonl"), step - c.eval_every, step);
                    let rec = EvalRecord {
                        fps,
                        method: method.name.clone(),
                        seed,
                        step,
                        val_loss,
                        rollout_mse: rep.mse_mean,
                        mse_per_chunk: rep.mse_per_chunk.clone(),
                        abnormal_ratio: rep.physics.abnormal_ratio,
                        gt_abnormal_ratio: rep.physics.gt_abnormal_ratio,
                        train_seconds,
                        step_seconds: seg.step_seconds,
                        eval_seconds: Some(t_eval.elapsed().as_secs_f64()),
                        train_video: seg.video,
                        train_mcp: seg.mcp,
                        backbone: backbone_hash.clone(),
                        device: Some(nf_worker::peak::device_name(&device)),
                    };
                    println!(
                        "study: fps {fps} {} seed {seed} step {step}: val loss {val_loss:.4}, rollout MSE {:.5}, abnormal {:?} ({train_seconds:.0} s)",
                        method.name, rep.mse_mean, rep.physics.abnormal_ratio
                    );
                    // one write per line: processes sharing the file append whole lines
                    log.write_all(format!("{}\n", serde_json::to_string(&rec)?).as_bytes())?;
                }
            }
        }
    }
    summarize(c)
}

/// The first 16 hex digits of `path`'s SHA-256 (the checkpoints' streaming digest).
fn file_digest(path: &Path) -> anyhow::Result<String> {
    let mut hex = nf_worker::checkpoint::manifest::digest_file(path)?.sha256;
    hex.truncate(16);
    Ok(hex)
}

/// Stage 1: the backbone, pretrained with teacher forcing on every frame
/// rate's training set (once: a finished pretraining is reused). Returns
/// its weights file.
fn pretrain(c: &StudyConfig, p: &Pretrain, stop: std::sync::Arc<nf_worker::StopFlag>) -> anyhow::Result<PathBuf> {
    let dir = c.pretrain_dir();
    let weights = dir.join("backbone.safetensors");
    if weights.is_file() {
        return Ok(weights);
    }
    let mut urls = vec![];
    for &fps in &c.fps {
        urls.push(format!("\"{}\"", ensure_data(c, fps)?.0.display()));
    }
    let mut set = c.set.clone();
    set.extend(["model.mcp.depths=0".to_string(), "objective.mcp_loss_weights=[]".to_string()]);
    set.extend(p.set.iter().cloned());
    set.extend([
        format!("job.seed={}", p.seed),
        format!("job.steps={}", p.steps),
        format!("job.out_dir=\"{}\"", dir.join("run").display()),
        format!("data.urls=[{}]", urls.join(", ")),
        // a checkpoint every `eval_every` steps: a pretraining cut by a device
        // call's deadline resumes there in the next call on the same machine
        format!("checkpoint.every={}", c.eval_every),
        "checkpoint.keep=1".into(),
        "metrics.port=0".into(),
    ]);
    let mut run = RunConfig::load(Some(&c.base), &set)?;
    run.synth = None;
    let t0 = std::time::Instant::now();
    train_run(&run, c.world, stop).map_err(|e| anyhow::anyhow!("pretraining: {e}"))?;
    let ckpt = nf_worker::checkpoint::latest(&run.checkpoint_dir()).context("no checkpoint after pretraining")?;
    std::fs::copy(ckpt.join("model.safetensors"), &weights)
        .with_context(|| format!("copying the backbone to {}", weights.display()))?;
    println!(
        "study: pretrained the backbone ({} steps on {} frame rates, {:.0} s): {}",
        p.steps,
        c.fps.len(),
        t0.elapsed().as_secs_f64(),
        weights.display()
    );
    Ok(weights)
}

/// Trains one of the study's runs with `world` ranks on the run's device:
/// one rank as a standalone run (`job.device`: a GPU study trains on the
/// GPU, where it is evaluated), more as rank threads, which compute on the
/// CPU, so a run that names CUDA there is refused rather than moved.
fn train_run(run: &RunConfig, world: usize, stop: std::sync::Arc<nf_worker::StopFlag>) -> Result<(), TrainError> {
    match (world, run.job.device) {
        (1, _) => nf_worker::launch::run_single(run, stop).map(drop),
        (w, DeviceKind::Cuda) => Err(TrainError::Config(format!(
            "study world = {w} with job.device = \"cuda\": the study's ranks run as threads, which compute on \
             the CPU; train on one GPU with world = 1"
        ))),
        (w, _) => nf_worker::launch::run_threads(run, w, stop).map(drop),
    }
}

/// The smallest difference of two arms' means that a two-sided test at 5%
/// detects with 80% power when each arm has `n` seeds of spread `sd`:
/// (z_0.975 + z_0.8)·√(2/n)·sd = 2.8·√(2/n)·sd (a normal approximation; with
/// one seed nothing is detectable: infinite).
pub fn min_detectable_difference(sd: f64, n: usize) -> f64 {
    if n < 2 {
        return f64::INFINITY;
    }
    2.8 * (2.0 / n as f64).sqrt() * sd
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let s = if v.len() > 1 { (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() } else { 0.0 };
    (m, s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};

    /// The tiny two-stage study of these tests, writing under `dir`: 2 frame
    /// rates, baseline and Next Forcing, one seed, 2 steps of each stage.
    fn tiny_study(dir: &Path) -> StudyConfig {
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny-cpu.toml");
        let method =
            |name: &str, set: &[&str]| Method { name: name.into(), set: set.iter().map(|s| s.to_string()).collect() };
        StudyConfig {
            base,
            set: [
                "job.log_every=1000",
                "parallel.batch_size=2",
                "data.frames=8",
                "data.streams=1",
                "data.shuffle_buffer=8",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            fps: vec![50.0, 100.0],
            seeds: vec![0],
            steps: 2,
            eval_every: 2,
            world: 1,
            out_dir: dir.join("study"),
            synth: SynthConfig {
                clips: 8,
                duration_s: 1.6,
                channels: 4,
                height: 8,
                width: 8,
                objects: 2,
                seed: 5,
                ..SynthConfig::default()
            },
            heldout_seed: 6,
            rollout: RolloutSettings { clips: 2, context_chunks: 1, chunks: 2, chunk_size: 2, steps: 2, batch: 2 },
            method: vec![
                method("baseline", &["model.mcp.depths=0", "objective.mcp_loss_weights=[]"]),
                method("next-forcing", &[]),
            ],
            pretrain: Some(Pretrain { steps: 2, set: vec![], seed: 7 }),
            temporal_compression: 4,
        }
    }

    /// A pretraining cut between checkpoints (here: killed after step 3 of 4,
    /// its last checkpoint at step 2, no backbone written yet) resumes at that
    /// checkpoint and ends with the same backbone, bit for bit, as one
    /// straight run.
    #[test]
    fn a_cut_pretraining_resumes_from_its_last_checkpoint() {
        let tmp = tempfile::tempdir().unwrap();
        let with = |dir: &str, steps: u64, set: &[&str]| {
            let mut c = tiny_study(&tmp.path().join(dir));
            c.pretrain = Some(Pretrain { steps, set: set.iter().map(|s| s.to_string()).collect(), seed: 7 });
            c
        };
        let go = |c: &StudyConfig| {
            pretrain(c, c.pretrain.as_ref().unwrap(), std::sync::Arc::new(nf_worker::StopFlag::default())).unwrap()
        };
        let want = std::fs::read(go(&with("straight", 4, &[]))).unwrap();
        // the cut: 3 steps, no final checkpoint (a killed run writes none)
        let first = go(&with("cut", 3, &["checkpoint.save_final=false"]));
        std::fs::remove_file(&first).unwrap();
        let resumed = with("cut", 4, &[]);
        let got = std::fs::read(go(&resumed)).unwrap();
        assert!(got == want, "the resumed pretraining's backbone differs from the straight run's");
        let metrics = std::fs::read_to_string(resumed.pretrain_dir().join("run").join("metrics.jsonl")).unwrap();
        let steps: Vec<u64> = metrics
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["step"].as_u64())
            .collect();
        assert_eq!(steps, [1, 2, 3, 3, 4], "resumed from step 2 (eval_every): only the step after it trained again");
    }

    /// The whole protocol at tiny sizes: a backbone pretrained on both frame
    /// rates, both arms post-trained from it, evaluated, summarised.
    #[test]
    fn the_two_stage_protocol_runs_end_to_end_on_the_cpu() {
        let tmp = tempfile::tempdir().unwrap();
        let c = tiny_study(tmp.path());
        assert_eq!(c.latent_fps(50.0), 12.5);
        let results = c.out_dir.join("results.jsonl");
        // --prepare: the sets and the backbone, no run
        run(&c, &Selection { prepare: true, ..Selection::default() }).unwrap();
        assert!(c.pretrain_dir().join("backbone.safetensors").is_file());
        assert!(c.data_dir(100.0, "heldout").join("done").is_file());
        assert!(read_records(&results).recs.is_empty());
        // then disjoint selections at once, sharing the results file
        let parts = [
            Selection { fps: vec![50.0], ..Selection::default() },
            Selection {
                fps: vec![100.0],
                methods: vec!["next-forcing".into()],
                seeds: vec![0],
                ..Selection::default()
            },
        ];
        std::thread::scope(|s| {
            for p in &parts {
                let c = &c;
                s.spawn(move || run(c, p).unwrap());
            }
        });
        assert_eq!(read_records(&results).recs.len(), 3, "fps 50 × 2 arms, fps 100 × next-forcing");
        // the rest: only fps 100's baseline runs
        run(&c, &Selection::default()).unwrap();
        let recs = read_records(&results).recs;
        assert_eq!(recs.len(), 4, "2 frame rates × 2 arms × 1 evaluation: {recs:?}");
        assert!(recs.iter().all(|r| r.val_loss.is_finite() && r.rollout_mse.is_finite()), "{recs:?}");
        // each evaluation carries its segment's training losses: the MCP arm's per depth
        assert!(recs.iter().all(|r| r.train_video.is_some_and(f64::is_finite)), "{recs:?}");
        for r in &recs {
            let active = r.train_mcp.iter().filter(|d| d.is_some()).count();
            match r.method.as_str() {
                "baseline" => assert_eq!(active, 0, "{r:?}"),
                _ => assert!(r.train_mcp.len() == 3 && r.train_mcp[0].is_some(), "{r:?}"),
            }
        }
        // the latents are sampled at fps / 4: 1.6 s at 12.5 latent fps = 20 frames
        let clips = nf_dataset::read_clips(&[c.data_dir(50.0, "train").display().to_string()], Some(1)).unwrap();
        assert_eq!(clips[0].latents.dim(1).unwrap(), 20);
        // stage 2 starts from the backbone: after 2 AdamW steps at lr 1e-3 (or less during
        // warm-up) a post-trained parameter is within a few 1e-3 of the backbone's, and far from
        // the seeded init of its own seed (the backbone was pretrained from seed 7)
        let (backbone, _) =
            nf_worker::checkpoint::read_tensors(&c.pretrain_dir().join("backbone.safetensors")).unwrap();
        let dir = c.run_dir(50.0, "baseline", 0).join("checkpoints");
        let ckpt = nf_worker::checkpoint::latest(&dir).unwrap();
        let (post, _) = nf_worker::checkpoint::read_tensors(&ckpt.join("model.safetensors")).unwrap();
        let name = "blocks.0.attn1.to_q.weight";
        let diff = |a: &Tensor, b: &Tensor| {
            (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
        };
        let from_backbone = diff(&post[name], &backbone[name]);
        assert!(from_backbone < 5e-3, "{name} moved {from_backbone} from the backbone in 2 steps");
        let run0 = RunConfig::load(Some(&c.base), &[]).unwrap();
        let fresh = WanModel::init(&run0.model, 0, DType::F32, &Device::Cpu).unwrap();
        let init = fresh.params.get(name).unwrap();
        assert!(diff(&post[name], &init) > 10.0 * from_backbone, "{name} did not start from the backbone");
        let md = std::fs::read_to_string(c.out_dir.join("summary.md")).unwrap();
        assert!(md.contains("## Gain against frame rate") && md.contains("| next-forcing |"), "{md}");
        assert!(c.out_dir.join("train_loss.png").is_file());
        assert!(md.contains("Protocol: a backbone pretrained 2 steps") && md.contains("fps / 4"), "{md}");
        // one seed: no difference is detectable, and the summary says so
        assert!(md.contains("Can this study tell the arms apart?") && md.contains("| inf% | **no** |"), "{md}");
        // every evaluation names the backbone's bytes and its device; the summary lists
        // them, with no warning while every arm started from one backbone
        let hash = file_digest(&c.pretrain_dir().join("backbone.safetensors")).unwrap();
        assert_eq!(hash.len(), 16);
        assert!(
            recs.iter().all(|r| r.backbone.as_ref() == Some(&hash) && r.device.as_deref() == Some("cpu")),
            "{recs:?}"
        );
        assert!(md.contains(&format!("| {hash} | cpu | 4 |")) && !md.contains("different backbones"), "{md}");
        // and where its time went: each segment's steps within its wall time, the evaluation timed
        assert!(
            recs.iter().all(|r| r.step_seconds.is_some_and(|s| s > 0.0 && s <= r.train_seconds)
                && r.eval_seconds.is_some_and(|s| s > 0.0)),
            "{recs:?}"
        );
        assert!(md.contains("## Time") && md.contains("| 50 | next-forcing | 1 |"), "{md}");
        // a second run reuses the backbone and every evaluation
        run(&c, &Selection::default()).unwrap();
        assert_eq!(read_records(&results).recs.len(), 4);
        // rows from another machine's backbone (a resumed study whose pretraining gave
        // other bits) are flagged
        let mut other = recs[0].clone();
        (other.seed, other.backbone) = (9, Some("0123456789abcdef".into()));
        // and an evaluation recorded twice (the first is used) and a line cut off are reported
        let mut again = recs[0].clone();
        again.rollout_mse = 1e6;
        let lines = format!(
            "{}\n{}\n{{\"fps\": 50.0, \"meth\n",
            serde_json::to_string(&other).unwrap(),
            serde_json::to_string(&again).unwrap()
        );
        std::fs::OpenOptions::new().append(true).open(&results).unwrap().write_all(lines.as_bytes()).unwrap();
        summarize(&c).unwrap();
        let md = std::fs::read_to_string(c.out_dir.join("summary.md")).unwrap();
        assert!(md.contains("come from 2 different backbones"), "{md}");
        assert!(md.contains("1 evaluations were recorded more than once"), "{md}");
        assert!(md.contains("**1 lines of results.jsonl are not evaluation records** (lines [7])"), "{md}");
        assert!(!md.contains("1000000"), "the duplicate's value is not used: {md}");
        // a selection the study does not have is refused, naming what it has
        for (bad, want) in [
            (
                Selection { fps: vec![25.0], ..Selection::default() },
                "--fps 25 is not one of the study's frame rates [50.0, 100.0]",
            ),
            (
                Selection { methods: vec!["nf".into()], ..Selection::default() },
                "--method nf is not one of the study's methods [\"baseline\", \"next-forcing\"]",
            ),
            (Selection { seeds: vec![3], ..Selection::default() }, "--seed 3 is not one of the study's seeds [0]"),
        ] {
            let e = run(&c, &bad).unwrap_err().to_string();
            assert!(e.contains(want), "{e}");
        }
    }

    /// A study run trains on the device its config names: a GPU study's
    /// pretraining once ran on the CPU for a whole device call (rank threads
    /// compute on the CPU). On a build without CUDA, naming it is an error
    /// naming the device, never a silent CPU run; several thread ranks on
    /// CUDA are refused with the rule.
    #[test]
    fn study_runs_train_on_the_device_they_name() {
        let tmp = tempfile::tempdir().unwrap();
        let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny-cpu.toml");
        let set = [
            "job.device=\"cuda\"".to_string(),
            format!("job.out_dir=\"{}\"", tmp.path().join("run").display()),
            format!("data.urls=[\"{}\"]", tmp.path().join("data").display()),
        ];
        let mut run = RunConfig::load(Some(&base), &set).unwrap();
        run.synth = None;
        let stop = || std::sync::Arc::new(nf_worker::StopFlag::default());
        let e = train_run(&run, 2, stop()).unwrap_err().to_string();
        assert!(e.contains("world = 2") && e.contains("world = 1"), "{e}");
        if !candle_core::utils::cuda_is_available() {
            let e = train_run(&run, 1, stop()).unwrap_err().to_string();
            assert!(e.contains("CUDA device 0"), "{e}");
        }
    }

    #[test]
    fn detectable_difference_follows_the_normal_approximation() {
        // 3 seeds of spread 0.01: 2.8 · √(2/3) · 0.01 = 0.022862
        assert!((min_detectable_difference(0.01, 3) - 0.022_862).abs() < 1e-6);
        assert!((min_detectable_difference(0.02, 8) - 0.028).abs() < 1e-12);
        assert!(min_detectable_difference(0.01, 1).is_infinite());
    }

    /// A study config of the repository and each arm's run config; every
    /// clip covers a training window at every frame rate.
    fn arms_of(file: &str) -> (StudyConfig, Vec<RunConfig>) {
        let c = StudyConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs").join(file)).unwrap();
        let runs: Vec<RunConfig> = c
            .method
            .iter()
            .map(|m| {
                let mut set = c.set.clone();
                set.extend(m.set.iter().cloned());
                RunConfig::load(Some(&c.base), &set).unwrap()
            })
            .collect();
        for (m, run) in c.method.iter().zip(&runs) {
            for &fps in &c.fps {
                let frames = (c.synth.duration_s * c.latent_fps(fps)).floor() as usize;
                assert!(frames >= run.data.frames, "{file} {}, {fps} fps: clips of {frames} latent frames", m.name);
            }
        }
        (c, runs)
    }

    /// configs/study-gpu.toml is the protocol issue 34 asks for: two stages,
    /// video frame rates, a main model of at least 20 M parameters, windows of
    /// 16 latent frames that every clip covers, MCP at 1 and 3 blocks.
    #[test]
    fn the_gpu_study_config_follows_the_protocol() {
        let (c, runs) = arms_of("study-gpu.toml");
        assert!(c.pretrain.as_ref().is_some_and(|p| p.steps >= 1000) && c.temporal_compression == 4);
        assert!(c.steps >= 5000 && c.seeds.len() >= 3, "{} steps, {} seeds", c.steps, c.seeds.len());
        let mut blocks = vec![];
        for (m, run) in c.method.iter().zip(&runs) {
            assert!(run.data.frames >= 16, "{}: {} frames", m.name, run.data.frames);
            if run.model.mcp_enabled() {
                blocks.push(run.model.mcp.blocks_per_depth);
            } else {
                let model = WanModel::init(&run.model, 0, DType::F32, &Device::Cpu).unwrap();
                assert!(model.main_param_count() >= 20_000_000, "{} parameters", model.main_param_count());
            }
        }
        blocks.sort();
        assert_eq!(blocks, vec![1, 3]);
        // rollouts of at least a second of motion at every frame rate, inside the window
        let r = &c.rollout;
        let frames = (r.context_chunks + r.chunks) * r.chunk_size;
        assert!(runs.iter().all(|run| frames <= run.data.frames), "{frames} rollout frames");
        for &fps in &c.fps {
            let seconds = (r.chunks * r.chunk_size) as f32 / c.latent_fps(fps);
            assert!(seconds >= 1.0, "{fps} fps: {seconds} s of motion rolled out");
        }
    }

    /// configs/study-pilot.toml is that protocol at CPU size: two stages,
    /// video frame rates, 16-frame windows every clip covers, a baseline.
    #[test]
    fn the_pilot_config_follows_the_gpu_protocol() {
        let (c, runs) = arms_of("study-pilot.toml");
        assert!(c.pretrain.is_some() && c.temporal_compression == 4);
        assert!(runs.iter().all(|r| r.data.frames >= 16));
        assert!(runs.iter().any(|r| !r.model.mcp_enabled()) && runs.iter().any(|r| r.model.mcp_enabled()));
    }
}
