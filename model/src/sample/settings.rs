//! The settings, conditioning and outputs of a rollout ([`super::generate`]).

use candle_core::Tensor;
use serde::{Deserialize, Serialize};

use crate::config::{ModelConfig, ObjectiveConfig};
use crate::error::{ModelError, Result};

/// Key tag of the initial noise of a generated chunk: `[SAMPLE_NOISE, sample, chunk]`.
/// Distinct from every tag of `rng::stream` (1–5, 16+k, 64–66), so sampling
/// noise never repeats a training draw.
pub const SAMPLE_NOISE: u64 = 0x5A;

/// Key tag of the initial noise of a chunk's generated actions (world-action
/// mode): `[SAMPLE_ACTION_NOISE, sample, chunk]`.
pub const SAMPLE_ACTION_NOISE: u64 = 0x5B;

/// Which inference mode (paper §3.5).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Zero-overhead: the main model alone, one chunk per trajectory.
    #[default]
    Standard,
    /// Parallel chunk generation: main model + depth-1 MCP, two chunks per trajectory.
    Parallel,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Standard => "standard",
            Mode::Parallel => "parallel",
        }
    }
}

impl std::str::FromStr for Mode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "standard" => Ok(Mode::Standard),
            "parallel" => Ok(Mode::Parallel),
            o => Err(format!("unknown inference mode `{o}` (standard, parallel)")),
        }
    }
}

/// Settings of one rollout.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SampleConfig {
    /// Chunk size M (latent frames per chunk), fixed for the rollout.
    pub chunk_size: usize,
    /// Chunk sizes the model was trained on (`objective.chunk_size_min..=max`); M must lie inside.
    pub trained_chunk_sizes: [usize; 2],
    /// Euler steps per trajectory.
    pub steps: usize,
    /// Attention window in block-id units (2 per chunk); 64 = unlimited for short clips.
    pub window: usize,
    /// Timestep shift of the Euler sigmas (s_main, `objective.shift_video`).
    pub shift: f64,
    /// Timestep shift of the actions' Euler sigmas in world-action mode (`objective.shift_action`).
    pub action_shift: f64,
    /// The most latent frames the KV cache may hold (a memory bound, as an
    /// LLM server's maximum context); None = unbounded. A rollout that would
    /// keep more (context and generated chunks within the window) is refused
    /// before it starts.
    pub max_cache_frames: Option<usize>,
    /// Text classifier-free guidance scale s; None = no CFG (one branch).
    pub cfg_scale: Option<f64>,
    pub mode: Mode,
    /// Seed of the initial noise.
    pub seed: u64,
    /// Global index of the batch's first sample: sample b draws its noise
    /// with key `[SAMPLE_NOISE, first_sample + b, chunk]`, whatever the batch.
    pub first_sample: u64,
    /// On a CUDA model, replay each trajectory's denoising passes from a
    /// CUDA graph recorded at its first step (`sample::graphed`): the same
    /// kernels on the same buffers, without the host's launches. Off: every
    /// pass launched from the host (for A/B runs). No effect on the CPU.
    pub cuda_graphs: bool,
}

impl Default for SampleConfig {
    fn default() -> Self {
        Self {
            chunk_size: 2,
            trained_chunk_sizes: [1, 4],
            steps: 8,
            window: 64,
            shift: 5.0,
            action_shift: 1.0,
            max_cache_frames: None,
            cfg_scale: None,
            mode: Mode::Standard,
            seed: 0,
            first_sample: 0,
            cuda_graphs: true,
        }
    }
}

impl SampleConfig {
    /// Defaults that follow a training objective: its s_main shift and chunk range.
    pub fn for_objective(obj: &ObjectiveConfig) -> Self {
        Self {
            trained_chunk_sizes: [obj.chunk_size_min, obj.chunk_size_max],
            shift: obj.shift_video,
            action_shift: obj.shift_action,
            window: obj.window_max,
            ..Self::default()
        }
    }

    /// Checks the settings against the model; errors give the numbers.
    pub fn validate(&self, model: &ModelConfig) -> Result<()> {
        let bad = |m: String| Err(ModelError::Input(m));
        let [lo, hi] = self.trained_chunk_sizes;
        if self.chunk_size < lo || self.chunk_size > hi || self.chunk_size == 0 {
            return bad(format!("chunk size M = {} is outside the trained range {lo}..={hi}", self.chunk_size));
        }
        if self.steps == 0 {
            return bad("steps = 0: a trajectory needs at least one Euler step".into());
        }
        if self.window == 0 {
            return bad("window = 0: the attention window must be at least 1 block".into());
        }
        if !(self.shift.is_finite() && self.shift > 0.0) {
            return bad(format!("shift {} must be a positive number", self.shift));
        }
        if !(self.action_shift.is_finite() && self.action_shift > 0.0) {
            return bad(format!("action shift {} must be a positive number", self.action_shift));
        }
        if self.max_cache_frames == Some(0) {
            return bad("max_cache_frames = 0: the KV cache must hold at least one chunk".into());
        }
        match self.cfg_scale {
            Some(s) if !s.is_finite() => return bad(format!("cfg scale {s} is not finite")),
            Some(_) if !model.has_text() => {
                return bad("text CFG requested but the model has no text conditioning (text_dim = 0)".into())
            }
            _ => {}
        }
        if self.mode == Mode::Parallel && !model.mcp_enabled() {
            return bad("parallel mode needs the depth-1 MCP module, but the model has mcp.depths = 0".into());
        }
        Ok(())
    }

    /// Latent frames the KV cache holds at most in a rollout of `chunks`
    /// chunks after `context_chunks`: every committed chunk, up to the
    /// ⌊window/2⌋ + 1 chunks the window keeps in view.
    pub fn cache_frames(&self, context_chunks: usize, chunks: usize) -> usize {
        (context_chunks + chunks).min(self.window / 2 + 1) * self.chunk_size
    }

    /// Refuses a rollout whose KV cache would exceed `max_cache_frames`,
    /// naming the numbers.
    pub fn check_cache(&self, context_chunks: usize, chunks: usize) -> Result<()> {
        match self.max_cache_frames {
            Some(limit) if self.cache_frames(context_chunks, chunks) > limit => Err(ModelError::Input(format!(
                "a rollout of {context_chunks} context + {chunks} generated chunks of M = {} keeps up to {} latent \
                 frames in the KV cache (window {} blocks), more than max_cache_frames = {limit}: generate fewer \
                 chunks, narrow the window or raise the limit",
                self.chunk_size,
                self.cache_frames(context_chunks, chunks),
                self.window
            ))),
            _ => Ok(()),
        }
    }

    /// Chunks produced by each trajectory of a rollout of `chunks` chunks:
    /// standard `[1; K]`; parallel `[2, 2, …]` with a last single chunk
    /// (main model only) when K is odd.
    pub fn plan(&self, chunks: usize) -> Vec<usize> {
        match self.mode {
            Mode::Standard => vec![1; chunks],
            Mode::Parallel => {
                let mut p = vec![2; chunks / 2];
                if chunks % 2 == 1 {
                    p.push(1);
                }
                p
            }
        }
    }
}

/// Conditioning of a rollout: text `(B, L_text, text_dim)`, actions
/// `(B, F, A, action_dim)` for every frame that is committed (context and
/// generated chunks: action-conditioned rollout with given actions).
#[derive(Clone, Debug, Default)]
pub struct Conditioning {
    pub text: Option<Tensor>,
    pub actions: Option<Tensor>,
}

/// Forward passes of a rollout (a CFG pass runs both branches as one batch
/// and counts once).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct PassCounts {
    /// Main-model passes over a noisy chunk (one per Euler step).
    pub main_denoise: usize,
    /// Main-model passes over clean tokens (context prefill and commits).
    pub main_commit: usize,
    /// Main-model passes over a chunk's noisy actions (world-action mode).
    #[serde(default)]
    pub action_denoise: usize,
    /// Depth-1 MCP passes over the next noisy chunk.
    pub mcp_denoise: usize,
    /// Depth-1 MCP passes over clean context tokens (its KV cache).
    pub mcp_commit: usize,
    /// Denoising trajectories (each `steps` main passes).
    pub trajectories: usize,
    /// Chunks generated.
    pub chunks: usize,
    /// Main denoising passes replayed from a CUDA graph (of `main_denoise`).
    #[serde(default)]
    pub replayed: usize,
}

impl PassCounts {
    pub fn main_forward(&self) -> usize {
        self.main_denoise + self.main_commit + self.action_denoise
    }
}

/// The output of [`super::generate`].
#[derive(Clone, Debug)]
pub struct Generated {
    /// `(B, C, K·M, H, W)`, f32: the generated chunks (without the context).
    pub latents: Tensor,
    /// `(B, (c0 + K)·M, A, action_dim)`, f32: the actions of the context's
    /// and the generated chunks, all decoded (world-action mode; None when
    /// actions were given or the model has none).
    pub actions: Option<Tensor>,
    pub counts: PassCounts,
    /// The most bytes the KV caches (main and MCP) held.
    pub peak_cache_bytes: usize,
    /// Bytes of the text's cached cross-attention keys/values.
    pub text_cache_bytes: usize,
    /// Why a trajectory's CUDA graph could not be recorded (its passes then
    /// ran from the host, with the same results); None when every one was.
    pub graph_error: Option<String>,
}
