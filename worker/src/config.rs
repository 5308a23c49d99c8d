//! The run config: one serde struct per concern, TOML on disk, every field
//! overridable on the command line (`--set section.field=value`).
//!
//! Precedence: command line > file > model preset > defaults. A `[model]`
//! table may name a `preset` (`tiny`, `small`, `wan5b`); its other keys
//! override the preset's fields. `worker train --print-config` and
//! `coordinator launch --print-config` show the resolved config.

use std::path::{Path, PathBuf};

use nf_model::{ModelConfig, ObjectiveConfig};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use thiserror::Error;

use crate::checkpoint::CheckpointConfig;
use crate::optim::OptimizerConfig;
use crate::parallel::ShardMode;

#[derive(Debug, Error)]
pub enum ConfigError {
    /// (`error`, not `source`: the message holds it, and a reporter that
    /// prints the cause chain would print it twice)
    #[error("reading config {path}: {error}")]
    Read { path: PathBuf, error: std::io::Error },
    #[error("config {path}: {msg}")]
    Parse { path: String, msg: String },
    #[error("override `{0}`: expected section.field=value")]
    Override(String),
    #[error("--set {arg}: {msg}")]
    BadOverride { arg: String, msg: String },
    #[error("invalid config: {0}")]
    Invalid(String),
}

/// Compute device.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceKind {
    /// CUDA device `local_rank` when built with `cuda` and one is present, else CPU.
    #[default]
    Auto,
    Cpu,
    Cuda,
}

/// Compute precision (master weights and optimizer state are always fp32).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ComputeDtype {
    /// f32 on CPU, bf16 on CUDA.
    #[default]
    Auto,
    F32,
    Bf16,
}

/// Collective backend.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// Threads in `launch --cpu`, NCCL on CUDA devices, TCP otherwise.
    #[default]
    Auto,
    Threads,
    Tcp,
    Nccl,
}

/// `[job]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobConfig {
    /// Job name (metrics `job` label, default output directory).
    pub name: String,
    /// Seed of everything random: init, data order, noise.
    pub seed: u64,
    /// Optimizer steps to train in total (a resumed run continues to this count).
    pub steps: u64,
    /// Output directory (checkpoints, logs, metrics log); "" = `runs/<name>`.
    pub out_dir: String,
    /// Console line every N steps when not on a terminal.
    pub log_every: u64,
    pub device: DeviceKind,
    pub dtype: ComputeDtype,
    /// Consecutive non-finite steps (skipped on all ranks) before the job stops.
    pub max_nonfinite_steps: u64,
    /// Write `<out_dir>/metrics.jsonl` (one line per step, rank 0).
    pub metrics_log: bool,
}

impl Default for JobConfig {
    fn default() -> Self {
        Self {
            name: "nf-train".into(),
            seed: 0,
            steps: 100,
            out_dir: String::new(),
            log_every: 10,
            device: DeviceKind::Auto,
            dtype: ComputeDtype::Auto,
            max_nonfinite_steps: 3,
            metrics_log: true,
        }
    }
}

/// `[parallel]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParallelConfig {
    /// Samples per rank per micro-batch (the global batch is batch_size ×
    /// accumulate × world).
    pub batch_size: usize,
    /// Micro-batches per optimizer step (gradient accumulation): each rank
    /// runs forward and backward `accumulate` times, sums the gradients and
    /// reduces once. World W × accumulate k trains on the same global batches
    /// as world W·k × accumulate 1 (equal within float tolerance).
    pub accumulate: usize,
    /// Element type of the gradient reduction: "f32", or "bf16" (half the
    /// bytes on the wire; threads and TCP add in f32, NCCL sums bf16
    /// buffers).
    pub reduce_dtype: crate::collective::ReduceDtype,
    /// What each rank holds: "none" (everything), "optimizer" (1/world of
    /// the optimizer state, ZeRO-1) or "full" (1/world of the parameters,
    /// gradients and optimizer state, ZeRO-3: needs objective.recompute =
    /// "blocks" and the threads or tcp backend; docs/scaling.md).
    pub shard: ShardMode,
    /// Gradient bucket size in MiB of f32 (PyTorch DDP's default is 25).
    pub bucket_mb: f64,
    /// Reduce each gradient bucket as soon as its gradients are final, while
    /// the backward goes on: on NCCL's communication stream, or on a
    /// communication thread (threads and TCP). The same parameters, bit for
    /// bit, as without (CPU backends).
    pub overlap: bool,
    pub backend: Backend,
    /// Deadline of every collective operation, ms.
    pub collective_timeout_ms: u64,
    /// Heartbeat period to the coordinator, ms.
    pub heartbeat_interval_ms: u64,
    /// The address rank 0 advertises for the TCP collective when the job
    /// spans hosts (a name or IP the other hosts reach it by); unset: this
    /// host's name. Local jobs use loopback.
    pub collective_host: Option<String>,
}

impl Default for ParallelConfig {
    fn default() -> Self {
        Self {
            batch_size: 2,
            accumulate: 1,
            reduce_dtype: crate::collective::ReduceDtype::F32,
            shard: ShardMode::None,
            bucket_mb: 25.0,
            overlap: true,
            backend: Backend::Auto,
            collective_timeout_ms: 120_000,
            heartbeat_interval_ms: 1000,
            collective_host: None,
        }
    }
}

impl ParallelConfig {
    /// Values per gradient bucket.
    pub fn bucket_elems(&self) -> usize {
        ((self.bucket_mb * 1024.0 * 1024.0 / 4.0) as usize).max(1024)
    }
}

/// `metrics.port`: written as a number (0 = off) or `"any"`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MetricsPort {
    Off,
    /// Rank r of a host serves `base + local_rank`.
    Base(u16),
    /// Each rank binds a port the kernel picks and reports it (its log line,
    /// the coordinator's Prometheus targets file).
    Any,
}

impl MetricsPort {
    pub fn is_on(self) -> bool {
        self != MetricsPort::Off
    }

    /// The port a rank binds (0: the kernel picks), or None when metrics are
    /// off; an error names a base port whose ranks run past 65535.
    pub fn for_local_rank(self, local_rank: usize) -> Result<Option<u16>, String> {
        match self {
            MetricsPort::Off => Ok(None),
            MetricsPort::Any => Ok(Some(0)),
            MetricsPort::Base(b) => u16::try_from(b as usize + local_rank).map(Some).map_err(|_| {
                format!(
                    "metrics.port = {b}: local rank {local_rank} would serve port {}, past 65535",
                    b as usize + local_rank
                )
            }),
        }
    }
}

impl std::fmt::Display for MetricsPort {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MetricsPort::Off => f.write_str("0"),
            MetricsPort::Base(p) => write!(f, "{p}"),
            MetricsPort::Any => f.write_str("any"),
        }
    }
}

/// `--metrics-port`-style text: a port, 0 (off) or `any`.
impl std::str::FromStr for MetricsPort {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "any" => Ok(MetricsPort::Any),
            t => t.parse::<i64>().map_err(|_| expected_port(format!("{t:?}"))).and_then(MetricsPort::from_number),
        }
    }
}

impl MetricsPort {
    /// 0 → off, 1..=65535 → a base port.
    fn from_number(n: i64) -> Result<Self, String> {
        match n {
            0 => Ok(MetricsPort::Off),
            n => u16::try_from(n).map(MetricsPort::Base).map_err(|_| expected_port(n)),
        }
    }
}

fn expected_port(got: impl std::fmt::Display) -> String {
    format!("expected a port 1..=65535, 0 (off) or \"any\", got {got}")
}

impl Serialize for MetricsPort {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            MetricsPort::Off => s.serialize_u16(0),
            MetricsPort::Base(p) => s.serialize_u16(*p),
            MetricsPort::Any => s.serialize_str("any"),
        }
    }
}

impl<'de> Deserialize<'de> for MetricsPort {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Num(i64),
            Text(String),
        }
        let raw = Raw::deserialize(d).map_err(|_| serde::de::Error::custom(expected_port("another type")))?;
        match raw {
            Raw::Num(n) => MetricsPort::from_number(n),
            Raw::Text(t) if t == "any" => Ok(MetricsPort::Any),
            Raw::Text(t) => Err(expected_port(format!("{t:?}"))),
        }
        .map_err(serde::de::Error::custom)
    }
}

/// `[metrics]`
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// Where `/metrics` is served: a base port (rank r of a host serves
    /// `port + local_rank`), `"any"` (each rank binds a port the kernel
    /// picks, for jobs sharing a host), or 0 = off.
    pub port: MetricsPort,
    /// Address to bind (`0.0.0.0` to be scraped from other hosts).
    pub bind: String,
    /// Device peak FLOP/s for MFU; 0 = measure a matmul at start-up.
    pub peak_flops: f64,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        Self { port: MetricsPort::Base(9400), bind: "127.0.0.1".into(), peak_flops: 0.0 }
    }
}

/// The whole run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    pub job: JobConfig,
    pub model: ModelConfig,
    pub objective: ObjectiveConfig,
    pub data: nf_dataset::DataConfig,
    /// If set, this synthetic set is generated into `synth.out` when that
    /// directory does not exist yet (the quickstart's first run); never into
    /// `data.urls` implicitly, never replacing anything ([`crate::synth`]).
    pub synth: Option<crate::data::SynthConfig>,
    pub optimizer: OptimizerConfig,
    pub parallel: ParallelConfig,
    pub checkpoint: CheckpointConfig,
    pub metrics: MetricsConfig,
    /// Warm start from pretrained weights (post-training); see `crate::init`.
    pub init: crate::init::InitConfig,
    /// Which CUDA kernels run (all on by default; off for A/B runs); the
    /// default honours `NF_FUSED=0` and the other variables of
    /// `nf_model::kernels::ENV_VARS`. See `nf_model::kernels`.
    pub kernels: nf_model::KernelConfig,
}

impl Default for RunConfig {
    fn default() -> Self {
        Self {
            job: JobConfig::default(),
            model: ModelConfig::tiny(),
            objective: ObjectiveConfig::default(),
            data: nf_dataset::DataConfig::default(),
            synth: None,
            optimizer: OptimizerConfig::default(),
            parallel: ParallelConfig::default(),
            checkpoint: CheckpointConfig::default(),
            metrics: MetricsConfig::default(),
            init: crate::init::InitConfig::default(),
            kernels: nf_model::KernelConfig::from_env(),
        }
    }
}

/// Parses `value` as a TOML value; a bare word is a string.
fn parse_value(value: &str) -> toml::Value {
    toml::from_str::<toml::Table>(&format!("v = {value}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()))
}

fn set_path(root: &mut toml::Table, path: &str, value: toml::Value) -> Result<(), ConfigError> {
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(ConfigError::Override(path.into()));
    }
    let mut t = root;
    for p in &parts[..parts.len() - 1] {
        let e = t.entry(p.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = e.as_table_mut().ok_or_else(|| ConfigError::Override(format!("{path}: `{p}` is not a table")))?;
    }
    t.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

impl RunConfig {
    /// Reads `path` (None = defaults only) and applies `overrides`
    /// (`section.field=value`, value in TOML syntax or a bare string).
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self, ConfigError> {
        let (text, name) = match path {
            Some(p) => (
                std::fs::read_to_string(p).map_err(|e| ConfigError::Read { path: p.to_path_buf(), error: e })?,
                p.display().to_string(),
            ),
            None => (String::new(), "<defaults>".to_string()),
        };
        Self::from_toml_str(&text, &name, overrides)
    }

    pub fn from_toml_str(text: &str, name: &str, overrides: &[String]) -> Result<Self, ConfigError> {
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| ConfigError::Parse { path: name.into(), msg: e.to_string() })?;
        // The file on its own first, then each override on top: an error is
        // reported against what caused it, the file or that `--set`.
        let mut cfg = Self::from_table(table.clone()).map_err(|msg| ConfigError::Parse { path: name.into(), msg })?;
        for o in overrides {
            let (k, v) = o.split_once('=').ok_or_else(|| ConfigError::Override(o.clone()))?;
            set_path(&mut table, k.trim(), parse_value(v.trim()))?;
            cfg = Self::from_table(table.clone()).map_err(|msg| ConfigError::BadOverride { arg: o.clone(), msg })?;
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// Deserialises a config table, the model preset expanded under the
    /// explicit model keys.
    fn from_table(mut table: toml::Table) -> Result<Self, String> {
        if let Some(toml::Value::Table(model)) = table.get_mut("model") {
            if let Some(p) = model.remove("preset") {
                let pname = p.as_str().ok_or("model.preset must be a string")?;
                let preset = ModelConfig::preset(pname).map_err(|e| e.to_string())?;
                let mut base = toml::Table::try_from(&preset).expect("model config serialises");
                merge(&mut base, std::mem::take(model));
                *model = base;
            }
        }
        toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| e.to_string())
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let inv = |m: String| Err(ConfigError::Invalid(m));
        self.model.validate().map_err(|e| ConfigError::Invalid(e.to_string()))?;
        self.objective.validate(&self.model).map_err(|e| ConfigError::Invalid(e.to_string()))?;
        self.optimizer.validate().map_err(ConfigError::Invalid)?;
        if self.parallel.batch_size == 0 {
            return inv("parallel.batch_size must be at least 1".into());
        }
        if self.parallel.accumulate == 0 {
            return inv(
                "parallel.accumulate = 0: it counts micro-batches per optimizer step and must be at least 1".into()
            );
        }
        if self.data.frames < self.objective.chunk_size_max {
            return inv(format!(
                "data.frames = {} is fewer than objective.chunk_size_max = {}: a sample must hold at least one chunk",
                self.data.frames, self.objective.chunk_size_max
            ));
        }
        if self.parallel.shard == ShardMode::Full && self.objective.recompute != nf_model::Recompute::Blocks {
            return inv("parallel.shard = \"full\" needs objective.recompute = \"blocks\" (it is \"none\"): a fully \
                 sharded block's gathered parameters are dropped after its forward and gathered again by its \
                 recomputed backward"
                .into());
        }
        if self.checkpoint.keep == 0 {
            return inv("checkpoint.keep must be at least 1".into());
        }
        if let Some(synth) = &self.synth {
            synth.validate().map_err(|e| ConfigError::Invalid(e.to_string()))?;
            if let Some(out) = &synth.out {
                crate::synth::validate_out(out).map_err(ConfigError::Invalid)?;
            }
        }
        self.init.validate(&self.model).map_err(ConfigError::Invalid)?;
        Ok(())
    }

    /// The resolved config as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("run config serialises")
    }

    pub fn out_dir(&self) -> PathBuf {
        if self.job.out_dir.is_empty() {
            PathBuf::from("runs").join(&self.job.name)
        } else {
            PathBuf::from(&self.job.out_dir)
        }
    }

    pub fn checkpoint_dir(&self) -> PathBuf {
        if self.checkpoint.dir.is_empty() {
            self.out_dir().join("checkpoints")
        } else {
            PathBuf::from(&self.checkpoint.dir)
        }
    }

    /// SHA-256 over what must not change across a resume: model, objective,
    /// data order and seed (not `[init]`: a resumed run ignores it). The
    /// post-training objective fields and `recompute_every` count only when
    /// set, so checkpoints written before they existed still resume.
    pub fn resume_hash(&self) -> String {
        let obj = &self.objective;
        let unset = [
            ("text_dropout", obj.text_dropout == 0.0),
            ("null_text", obj.null_text.is_empty()),
            ("action_channels", obj.action_channels.is_empty()),
            ("recompute_every", obj.recompute_every == 1),
        ];
        // serde_json's map is sorted (no preserve_order): removing the keys
        // gives exactly the map of the objective before these fields existed
        let mut objective = serde_json::to_value(obj).expect("serialises");
        let fields = objective.as_object_mut().expect("a struct");
        for (key, _) in unset.iter().filter(|(_, u)| *u) {
            fields.remove(*key);
        }
        let v = serde_json::json!({
            "model": self.model, "objective": objective, "data": self.data, "seed": self.job.seed,
        });
        hex::encode(Sha256::digest(serde_json::to_vec(&v).expect("serialises")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fields added to the objective after checkpoints were written count
    /// in the resume hash only when set: the default config's hash is the
    /// one it had before `recompute_every` existed (the value printed by the
    /// build before it), and setting the field changes it.
    #[test]
    fn a_new_objective_field_at_its_default_keeps_the_resume_hash() {
        let d = RunConfig::default();
        assert_eq!(d.resume_hash(), "92cbb2ccb62789ccba2d60dfb8f4f440d9fdf214fd83e86332d1ee45a9013d93");
        let mut c = d.clone();
        c.objective.recompute = nf_model::Recompute::Blocks;
        let blocks = c.resume_hash();
        c.objective.recompute_every = 2;
        assert_ne!(c.resume_hash(), blocks, "recompute_every changes what a resume must match");
    }

    #[test]
    fn preset_then_file_then_overrides() {
        let text = r#"
            [job]
            steps = 7
            [model]
            preset = "small"
            layers = 2
            [model.mcp]
            fusion_layers = [0, 1]
            blocks_per_depth = 1
        "#;
        let c = RunConfig::from_toml_str(text, "t", &["model.dim=512".into(), "job.name=abc".into()]).unwrap();
        assert_eq!(c.job.steps, 7);
        assert_eq!(c.job.name, "abc");
        assert_eq!(c.model.layers, 2);
        assert_eq!(c.model.dim, 512);
        assert_eq!(c.model.ffn_dim, ModelConfig::small().ffn_dim);
        assert_eq!(c.model.mcp.fusion_layers, vec![0, 1]);
        let back = RunConfig::from_toml_str(&c.to_toml(), "printed", &[]).unwrap();
        assert_eq!(back, c);
    }

    /// The kernel switches and the collective host are config: shown by
    /// `--print-config` (the TOML round trip), set by `--set`, checked.
    #[test]
    fn kernel_switches_and_collective_host_are_config() {
        let cfg = RunConfig::from_toml_str(
            "",
            "test",
            &["kernels.fused=false".into(), "parallel.collective_host=\"10.0.0.7\"".into()],
        )
        .unwrap();
        assert!(!cfg.kernels.fused && cfg.kernels.linear_lt && cfg.kernels.multi_tensor && cfg.kernels.pool_retain);
        assert_eq!(cfg.parallel.collective_host.as_deref(), Some("10.0.0.7"));
        let text = toml::to_string(&cfg).unwrap();
        assert!(text.contains("[kernels]") && text.contains("fused = false"), "{text}");
        assert_eq!(RunConfig::from_toml_str(&text, "printed", &[]).unwrap(), cfg);
        let e = RunConfig::from_toml_str("[kernels]\nflash = true\n", "test", &[]).unwrap_err().to_string();
        assert!(e.contains("flash"), "{e}");
    }

    #[test]
    fn unknown_fields_and_bad_values_are_refused() {
        let e = RunConfig::from_toml_str("[job]\nstepz = 3\n", "t", &[]).unwrap_err().to_string();
        assert!(e.contains("stepz"), "{e}");
        let e = RunConfig::from_toml_str("[model]\npreset = \"giant\"\n", "t", &[]).unwrap_err().to_string();
        assert!(e.contains("giant"), "{e}");
        let e = RunConfig::from_toml_str("", "t", &["parallel.batch_size=0".into()]).unwrap_err().to_string();
        assert!(e.contains("batch_size"), "{e}");
        assert!(RunConfig::from_toml_str("", "t", &["novalue".into()]).is_err());
    }

    /// `metrics.port`: a base port, 0 (off) or "any", from a file or `--set`,
    /// printed back as written; anything else is refused naming the value.
    #[test]
    fn metrics_port_is_a_number_zero_or_any() {
        for (set, want) in [("9500", MetricsPort::Base(9500)), ("0", MetricsPort::Off), ("any", MetricsPort::Any)] {
            let c = RunConfig::from_toml_str("", "t", &[format!("metrics.port={set}")]).unwrap();
            assert_eq!(c.metrics.port, want, "{set}");
            assert_eq!(RunConfig::from_toml_str(&c.to_toml(), "printed", &[]).unwrap(), c);
        }
        let c = RunConfig::from_toml_str("[metrics]\nport = \"any\"\n", "t", &[]).unwrap();
        assert_eq!(c.metrics.port, MetricsPort::Any);
        for bad in ["70000", "-1", "auto", "\"9400\""] {
            let e = RunConfig::from_toml_str("", "t", &[format!("metrics.port={bad}")]).unwrap_err().to_string();
            assert!(e.contains("metrics.port") && e.contains("\"any\""), "{bad}: {e}");
        }
        assert_eq!("any".parse(), Ok(MetricsPort::Any));
        assert_eq!("0".parse(), Ok(MetricsPort::Off));
        assert_eq!("9399".parse(), Ok(MetricsPort::Base(9399)));
        assert!("x".parse::<MetricsPort>().unwrap_err().contains("\"x\""));
        assert_eq!(MetricsPort::Base(9400).for_local_rank(3), Ok(Some(9403)));
        assert_eq!(MetricsPort::Any.for_local_rank(3), Ok(Some(0)));
        assert_eq!(MetricsPort::Off.for_local_rank(3), Ok(None));
        let e = MetricsPort::Base(65535).for_local_rank(1).unwrap_err();
        assert!(e.contains("65535") && e.contains("local rank 1"), "{e}");
    }
}
