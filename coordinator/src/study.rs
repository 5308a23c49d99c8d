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
    /// The steps this segment's run trained, alone (their `step_seconds`
    /// summed; None in records from before this field).
    #[serde(default)]
    pub step_seconds: Option<f64>,
    /// How many steps the segment's run trained: from the checkpoint it
    /// resumed (`eval_every` for a whole segment; fewer after a run stopped
    /// by SIGTERM mid-segment; None in records from before this field).
    #[serde(default)]
    pub trained_steps: Option<u64>,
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
    /// The steps each arm is evaluated at: every `eval_every` up to `steps`.
    pub fn eval_steps(&self) -> Vec<u64> {
        (self.eval_every..=self.steps).step_by(self.eval_every as usize).collect()
    }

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

    /// The run of one arm's segment ending at `step`: the study's and the
    /// method's sets, its seed, data and directory; post-trained from
    /// `backbone` where there is one (a resumed segment ignores it).
    fn arm_run(
        &self,
        method: &Method,
        seed: u64,
        step: u64,
        dir: &Path,
        train: &Path,
        backbone: Option<&Path>,
    ) -> anyhow::Result<RunConfig> {
        let mut set = self.set.clone();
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
        if let Some(b) = backbone {
            set.push(format!("init.from=\"{}\"", b.display()));
        }
        let mut run = RunConfig::load(Some(&self.base), &set)?;
        // the study's sets are generated by `ensure_data`, never by a run
        run.synth = None;
        Ok(run)
    }

    fn run_dir(&self, fps: f32, method: &str, seed: u64) -> PathBuf {
        self.out_dir.join(format!("fps{fps}")).join(method).join(format!("seed{seed}"))
    }
}

/// Generates (once) the training and held-out sets of one frame rate.
fn ensure_data(c: &StudyConfig, fps: f32) -> anyhow::Result<(PathBuf, PathBuf)> {
    Ok((ensure_split(c, fps, "train")?, ensure_split(c, fps, "heldout")?))
}

/// Generates (once) one split ("train" or "heldout") of one frame rate: the
/// synthetic generator is deterministic, so the summary can regenerate the
/// held-out clips its trivial references need on a machine that has only
/// `results.jsonl` (the device's figures, summarised on the CPU).
fn ensure_split(c: &StudyConfig, fps: f32, split: &str) -> anyhow::Result<PathBuf> {
    let (seed, clips) = match split {
        "train" => (c.synth.seed, c.synth.clips),
        "heldout" => (c.heldout_seed, c.rollout.clips),
        other => bail!("study: no data split {other:?} (train or heldout)"),
    };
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
    Ok(dir)
}

/// What `results.jsonl` holds. Each arm's curve comes from one backbone:
/// a study resumed on a machine whose pretraining gave other bits trains
/// an unfinished arm again from the new backbone, and its evaluations must
/// not be spliced onto the old ones (issue 34: an arm once held steps
/// 500–3 000 of one backbone and 3 500–5 000 of another). The lines that
/// are not a record (a write cut off, an edit) are counted, not dropped in
/// silence.
#[derive(Debug, Default)]
struct Records {
    /// Every evaluation read, one per (fps, method, seed, step, backbone)
    /// (the first where one was recorded twice): what `run` resumes from.
    all: Vec<EvalRecord>,
    /// Each (fps, method, seed) arm's evaluations from one backbone, the one
    /// with the most of them (a finished arm's), on a tie the one recorded
    /// last: what the summary reports.
    recs: Vec<EvalRecord>,
    /// Evaluations of an arm from its other backbones (left out of `recs`).
    superseded: usize,
    /// 1-based numbers of the non-empty lines that did not parse.
    unreadable: Vec<usize>,
    /// Records of an evaluation already read (left out).
    duplicates: usize,
}

/// An evaluation's arm: (fps bits, method, seed).
type Arm = (u32, String, u64);

fn arm_of(r: &EvalRecord) -> Arm {
    (r.fps.to_bits(), r.method.clone(), r.seed)
}

fn read_records(path: &Path) -> Records {
    let mut out = Records::default();
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let mut seen = std::collections::HashSet::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        match serde_json::from_str::<EvalRecord>(line) {
            Ok(r) => {
                if seen.insert((arm_of(&r), r.step, r.backbone.clone())) {
                    out.all.push(r);
                } else {
                    out.duplicates += 1;
                }
            }
            Err(_) => out.unreadable.push(i + 1),
        }
    }
    // per arm and backbone: evaluations and the position of the last one
    let mut groups: std::collections::HashMap<(Arm, Option<String>), (usize, usize)> = Default::default();
    for (i, r) in out.all.iter().enumerate() {
        let g = groups.entry((arm_of(r), r.backbone.clone())).or_default();
        *g = (g.0 + 1, i);
    }
    let mut best: std::collections::HashMap<Arm, (usize, usize, Option<String>)> = Default::default();
    for ((arm, backbone), (n, last)) in groups {
        let b = best.entry(arm).or_insert((0, 0, None));
        if (n, last) > (b.0, b.1) {
            *b = (n, last, backbone);
        }
    }
    let (recs, other): (Vec<EvalRecord>, Vec<EvalRecord>) =
        out.all.iter().cloned().partition(|r| best.get(&arm_of(r)).is_some_and(|b| b.2 == r.backbone));
    (out.recs, out.superseded) = (recs, other.len());
    out
}

/// The evaluations `run` skips for one arm: every one where the arm is
/// finished (from any backbone: whole arms carry across machines), else
/// those recorded from `backbone`, the one this run trains from.
fn done_steps(read: &Records, c: &StudyConfig, arm: &Arm, backbone: &Option<String>) -> Vec<u64> {
    let steps = c.eval_steps();
    let of = |b: &Option<String>| -> Vec<u64> {
        read.all.iter().filter(|r| &arm_of(r) == arm && &r.backbone == b).map(|r| r.step).collect()
    };
    let chosen = read.recs.iter().find(|r| &arm_of(r) == arm).map(|r| of(&r.backbone));
    match chosen {
        Some(done) if steps.iter().all(|s| done.contains(s)) => steps,
        _ => of(backbone),
    }
}

/// Runs (or resumes) the study's selected part, then writes the summary of
/// everything recorded.
pub fn run(c: &StudyConfig, only: &Selection) -> anyhow::Result<()> {
    run_until(c, only, std::sync::Arc::new(nf_worker::StopFlag::default()))
}

/// [`run`], stopped by `stop`: preempted (SIGTERM to `coordinator study`, as
/// a device call's deadline sends), the run in progress checkpoints at its
/// next step and the study returns its [`TrainError::Preempted`], so the
/// next call resumes that arm there, not at its last evaluation.
pub fn run_until(c: &StudyConfig, only: &Selection, stop: std::sync::Arc<nf_worker::StopFlag>) -> anyhow::Result<()> {
    only.check(c)?;
    std::fs::create_dir_all(&c.out_dir)?;
    let results = c.out_dir.join("results.jsonl");
    let read = read_records(&results);
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(&results)?;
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
                let done = done_steps(&read, c, &(fps.to_bits(), method.name.clone(), seed), &backbone_hash);
                let checkpoints = c.arm_run(method, seed, c.steps, &dir, &train, backbone.as_deref())?.checkpoint_dir();
                let plan = arm_plan(&c.eval_steps(), &done, nf_worker::checkpoint::latest_step(&checkpoints))
                    .with_context(|| format!("{} fps {fps} seed {seed} ({})", method.name, checkpoints.display()))?;
                for (step, evaluate) in plan {
                    let run = c.arm_run(method, seed, step, &dir, &train, backbone.as_deref())?;
                    let from = nf_worker::checkpoint::latest_step(&checkpoints).unwrap_or(0);
                    let t0 = std::time::Instant::now();
                    train_run(&run, c.world, stop.clone())
                        .map_err(|e| run_error(e, format!("{} fps {fps} seed {seed} to step {step}", method.name)))?;
                    let train_seconds = t0.elapsed().as_secs_f64();
                    if !evaluate {
                        continue;
                    }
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
                    // the losses over the evaluation's interval; the time over this run's own steps
                    let seg = segment(&dir.join("metrics.jsonl"), step - c.eval_every, step);
                    let own = segment(&dir.join("metrics.jsonl"), from.min(step), step);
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
                        step_seconds: own.step_seconds,
                        trained_steps: Some(step - from.min(step)),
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

/// The training segments an arm still needs, as (end step, evaluate): one
/// per evaluation step up to the last one not recorded. A recorded step is
/// trained to but not evaluated again, so the run checkpoints there as a
/// fresh arm's does: an arm whose evaluations came from a lost machine,
/// trained to its first missing step in one run, would checkpoint only at
/// that run's end, and a device call's deadline would lose all of it. A
/// segment ending at or before the arm's
/// latest checkpoint (`checkpoint`) is done; one ending there that is not
/// evaluated yet resumes with nothing to train and is evaluated.
fn arm_plan(eval_steps: &[u64], done: &[u64], checkpoint: Option<u64>) -> anyhow::Result<Vec<(u64, bool)>> {
    let Some(last) = eval_steps.iter().copied().filter(|s| !done.contains(s)).max() else {
        return Ok(vec![]);
    };
    let at = checkpoint.unwrap_or(0);
    let mut plan = vec![];
    for &step in eval_steps.iter().filter(|&&s| s <= last) {
        let evaluate = !done.contains(&step);
        if step < at && evaluate {
            bail!(
                "the latest checkpoint, step {at}, is past step {step}, which has no evaluation: \
                 remove the arm's checkpoints to train it again"
            );
        }
        if step > at || (step == at && evaluate) {
            plan.push((step, evaluate));
        }
    }
    Ok(plan)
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
    train_run(&run, c.world, stop).map_err(|e| run_error(e, "pretraining".into()))?;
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

/// A study run's error, said where (`at`); a preemption stays a
/// [`TrainError`] (`coordinator study` exits with the trainer's code for
/// it, 6: checkpoint written).
fn run_error(e: TrainError, at: String) -> anyhow::Error {
    match e {
        TrainError::Preempted { .. } => anyhow::Error::new(e).context(at),
        e => anyhow::anyhow!("{at}: {e}"),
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
mod tests;
