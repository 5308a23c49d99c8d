//! Model and objective configuration, with the named presets of DESIGN §3.
//!
//! Everything in a preset is a config field; presets are named defaults.
//! Sentinel values are documented on each field (`0` = "off" for optional
//! streams).

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Architecture of the main model (a Wan2.2-style DiT) and of its MCP chain.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Hidden width D of every token.
    pub dim: usize,
    /// Attention heads; `dim / heads` is the head width and must be even.
    pub heads: usize,
    /// Transformer blocks of the main model.
    pub layers: usize,
    /// Inner width of each block's feed-forward network.
    pub ffn_dim: usize,
    /// VAE latent channels C.
    pub latent_channels: usize,
    /// Patch size (frames, height, width) in latent cells; frames must be 1.
    pub patch: [usize; 3],
    /// Text tokens per sample L_text (the batch's text embedding is [B, L_text, text_dim]).
    /// Ignored when `text_dim` is 0.
    pub text_len: usize,
    /// Width of the precomputed text embedding; 0 = no text conditioning
    /// (no cross-attention, no text projection).
    pub text_dim: usize,
    /// Width of one action vector; 0 = video-only model (no action stream).
    pub action_dim: usize,
    /// Actions per latent frame A (one token each). Ignored when `action_dim` is 0.
    pub actions_per_frame: usize,
    /// Width of the sinusoidal timestep features fed to the time embedder.
    pub freq_dim: usize,
    /// Epsilon of every LayerNorm and RMSNorm.
    pub eps: f64,
    /// RoPE base θ.
    pub rope_theta: f64,
    /// Std of the normal init of the output heads ("small random head",
    /// instead of Wan's zero head which zeroes every other gradient at step 0).
    pub head_init_std: f64,
    /// Multi-chunk prediction modules.
    pub mcp: McpConfig,
}

/// The MCP chain (§3.2–3.3 of the paper).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct McpConfig {
    /// Number of MCP depths K (next¹ … next^K chunk); 0 = MCP off (the baseline).
    pub depths: usize,
    /// Transformer blocks per depth.
    pub blocks_per_depth: usize,
    /// 0-based main-model layers whose outputs are fused (Eq. 5). A single
    /// entry `[layers-1]` is the "last layer only" ablation.
    pub fusion_layers: Vec<usize>,
    /// Initialise each depth's blocks as copies of the main model's last
    /// `blocks_per_depth` blocks (otherwise: fresh init like any block).
    pub init_from_backbone: bool,
}

impl Default for McpConfig {
    fn default() -> Self {
        ModelConfig::tiny().mcp
    }
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self::tiny()
    }
}

impl ModelConfig {
    /// Test preset (DESIGN §3 table): tiny enough that a forward+backward
    /// takes milliseconds on one CPU core, with every mechanism present.
    pub fn tiny() -> Self {
        Self {
            dim: 64,
            heads: 4,
            layers: 4,
            ffn_dim: 128,
            latent_channels: 4,
            patch: [1, 2, 2],
            text_len: 4,
            text_dim: 16,
            action_dim: 4,
            actions_per_frame: 2,
            freq_dim: 256,
            eps: 1e-6,
            rope_theta: 1e4,
            head_init_std: 0.02,
            mcp: McpConfig {
                depths: 3,
                blocks_per_depth: 1,
                fusion_layers: vec![0, 1, 2, 3],
                init_from_backbone: true,
            },
        }
    }

    /// GPU benchmark preset: Wan geometry at 1/3 width and 12 layers; 48
    /// latent channels and 30-dim actions as LingBot-VA's RoboTwin setup
    /// (16 actions per latent frame, `va_robotwin_cfg.py`).
    pub fn small() -> Self {
        Self {
            dim: 1024,
            heads: 16,
            layers: 12,
            ffn_dim: 4096,
            latent_channels: 48,
            patch: [1, 2, 2],
            text_len: 64,
            text_dim: 1024,
            action_dim: 30,
            actions_per_frame: 16,
            freq_dim: 256,
            eps: 1e-6,
            rope_theta: 1e4,
            head_init_std: 0.02,
            mcp: McpConfig {
                depths: 3,
                blocks_per_depth: 3,
                fusion_layers: vec![1, 5, 8, 11],
                init_from_backbone: true,
            },
        }
    }

    /// Wan2.2-TI2V-5B as used by LingBot-VA / Next Forcing
    /// (`WanTransformer3DModel` defaults; `mcp_train_config.py`: 3 depths × 3
    /// blocks, collect layers [3, 11, 19, 29]); umT5-XXL text 512×4096.
    pub fn wan5b() -> Self {
        Self {
            dim: 3072,
            heads: 24,
            layers: 30,
            ffn_dim: 14336,
            latent_channels: 48,
            patch: [1, 2, 2],
            text_len: 512,
            text_dim: 4096,
            action_dim: 30,
            actions_per_frame: 16,
            freq_dim: 256,
            eps: 1e-6,
            rope_theta: 1e4,
            head_init_std: 0.02,
            mcp: McpConfig {
                depths: 3,
                blocks_per_depth: 3,
                fusion_layers: vec![3, 11, 19, 29],
                init_from_backbone: true,
            },
        }
    }

    /// A preset by name: `tiny`, `small`, `wan5b`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "wan5b" => Ok(Self::wan5b()),
            other => {
                Err(ModelError::Config(format!("unknown model preset {other:?}; expected one of tiny, small, wan5b")))
            }
        }
    }

    pub fn head_dim(&self) -> usize {
        self.dim / self.heads
    }
    /// Values per video token: C · p_t · p_h · p_w.
    pub fn patch_dim(&self) -> usize {
        self.latent_channels * self.patch[0] * self.patch[1] * self.patch[2]
    }
    pub fn has_text(&self) -> bool {
        self.text_dim > 0
    }
    pub fn has_actions(&self) -> bool {
        self.action_dim > 0
    }
    pub fn mcp_enabled(&self) -> bool {
        self.mcp.depths > 0
    }

    /// Checks every cross-field constraint; errors show the numbers.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::Config(m));
        if self.dim == 0 || self.heads == 0 || self.layers == 0 || self.ffn_dim == 0 {
            return bad(format!(
                "dim, heads, layers and ffn_dim must be positive (got {}, {}, {}, {})",
                self.dim, self.heads, self.layers, self.ffn_dim
            ));
        }
        if !self.dim.is_multiple_of(self.heads) {
            return bad(format!("dim {} is not divisible by heads {}", self.dim, self.heads));
        }
        let hd = self.head_dim();
        if !hd.is_multiple_of(2) || hd < 6 {
            return bad(format!(
                "head width dim/heads = {hd} must be even and at least 6 (3D RoPE splits it in three rotated parts)"
            ));
        }
        if self.patch[0] != 1 || self.patch[1] == 0 || self.patch[2] == 0 {
            return bad(format!("patch {:?} must be [1, ph, pw] with ph, pw > 0", self.patch));
        }
        if self.latent_channels == 0 {
            return bad("latent_channels must be positive".into());
        }
        if self.freq_dim == 0 || !self.freq_dim.is_multiple_of(2) {
            return bad(format!("freq_dim {} must be positive and even", self.freq_dim));
        }
        if self.has_text() && self.text_len == 0 {
            return bad(format!("text_dim is {} but text_len is 0", self.text_dim));
        }
        if self.has_actions() && self.actions_per_frame == 0 {
            return bad(format!("action_dim is {} but actions_per_frame is 0", self.action_dim));
        }
        if self.mcp_enabled() {
            let m = &self.mcp;
            if m.blocks_per_depth == 0 {
                return bad("mcp.blocks_per_depth must be positive when mcp.depths > 0".into());
            }
            if m.fusion_layers.is_empty() {
                return bad("mcp.fusion_layers is empty; MCP needs at least one fused layer".into());
            }
            let mut seen = m.fusion_layers.clone();
            seen.sort_unstable();
            seen.dedup();
            if seen.len() != m.fusion_layers.len() {
                return bad(format!("mcp.fusion_layers {:?} has duplicates", m.fusion_layers));
            }
            if let Some(&l) = m.fusion_layers.iter().find(|&&l| l >= self.layers) {
                return bad(format!("mcp.fusion_layers names layer {l} but the model has layers 0..{}", self.layers));
            }
            if m.init_from_backbone && m.blocks_per_depth > self.layers {
                return bad(format!(
                    "mcp.blocks_per_depth {} exceeds the {} main-model layers it would be copied from",
                    m.blocks_per_depth, self.layers
                ));
            }
        }
        Ok(())
    }
}

/// The training objective: schedules, loss weights, the per-step random
/// structure (chunk size, window, noisy-history augmentation, text dropout)
/// and which action channels are real.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObjectiveConfig {
    /// Grid points T of the sigma schedule (σ_i = 1 − i/T).
    pub num_train_timesteps: usize,
    /// Timestep shift s of the video stream (s_main).
    pub shift_video: f64,
    /// Timestep shift of the action stream.
    pub shift_action: f64,
    /// Timestep shift of every MCP depth (s_mcp).
    pub shift_mcp: f64,
    /// w_k of L = L_video + L_action + Σ_k w_k L_k^MCP; one per MCP depth.
    pub mcp_loss_weights: Vec<f64>,
    /// Probability, per step, of noisy-history augmentation of the clean copy.
    pub noisy_history_prob: f64,
    /// History noise ids are drawn from `noisy_history_min_id..T` of the video schedule.
    pub noisy_history_min_id: usize,
    /// Chunk size M (latent frames per chunk) is drawn from `chunk_size_min..=chunk_size_max`.
    pub chunk_size_min: usize,
    pub chunk_size_max: usize,
    /// Attention window (block-id units) drawn from `window_min..=window_max`.
    pub window_min: usize,
    pub window_max: usize,
    /// Activation recomputation: `"none"` keeps every block's activations
    /// for backward; `"blocks"` keeps only each block's input and recomputes
    /// the rest in backward (main and MCP blocks; ~1/3 more block compute,
    /// activation memory ~1 tensor per block instead of a dozen).
    pub recompute: Recompute,
    /// With `recompute = "blocks"`: every n-th block of each stack (the main
    /// blocks, each MCP depth's) is recomputed, blocks 0, n, 2n, …; the
    /// others keep their activations (torchtitan's selective layer
    /// checkpointing, `selective_ac_option = "n"`). 1 (the default): every
    /// block. Memory and backward time fall between "none" and every block.
    pub recompute_every: usize,
    /// Probability that a sample's text embedding is replaced by the null
    /// text embedding (classifier-free guidance training), drawn per sample
    /// from the keyed generator (`draws::text_dropped`). 0 = off (the
    /// default, so runs and golden values without it are unchanged); the
    /// official LingBot-VA / Next Forcing recipe uses 0.1 (`cfg_prob`).
    pub text_dropout: f64,
    /// The null text embedding: "" = zeros of `[text_len, text_dim]`, else a
    /// safetensors file holding exactly one tensor of that shape (or
    /// `[1, text_len, text_dim]`), e.g. umT5's embedding of "" converted from
    /// LingBot-VA's `empty_emb.pt`. Used by text dropout in training and by
    /// the unconditional branch of CFG in `worker generate`; read by the worker.
    pub null_text: String,
    /// Action channels that are real (0-based, `< action_dim`); the others
    /// are padding: their values are zeroed before noising (so they never
    /// reach the model) and the action loss ignores them, normalised per
    /// frame by the count of real channels (LingBot-VA's `actions_mask`).
    /// Empty = every channel is real (the default).
    pub action_channels: Vec<usize>,
}

/// See [`ObjectiveConfig::recompute`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Recompute {
    #[default]
    None,
    Blocks,
}

impl Default for ObjectiveConfig {
    /// Appendix C and LingBot-VA/Next Forcing `train.py`.
    fn default() -> Self {
        Self {
            num_train_timesteps: 1000,
            shift_video: 5.0,
            shift_action: 1.0,
            shift_mcp: 10.0,
            mcp_loss_weights: vec![0.5, 0.2, 0.1],
            noisy_history_prob: 0.5,
            noisy_history_min_id: 500,
            chunk_size_min: 1,
            chunk_size_max: 4,
            window_min: 4,
            window_max: 64,
            recompute: Recompute::None,
            recompute_every: 1,
            text_dropout: 0.0,
            null_text: String::new(),
            action_channels: vec![],
        }
    }
}

impl ObjectiveConfig {
    pub fn validate(&self, model: &ModelConfig) -> Result<()> {
        let bad = |m: String| Err(ModelError::Config(m));
        if self.num_train_timesteps < 2 {
            return bad(format!("num_train_timesteps {} must be at least 2", self.num_train_timesteps));
        }
        if self.recompute_every == 0 {
            return bad("recompute_every must be at least 1 (1: every block recomputed)".into());
        }
        if self.recompute_every != 1 && self.recompute == Recompute::None {
            return bad(format!(
                "recompute_every = {} needs recompute = \"blocks\" (with \"none\" no block is recomputed)",
                self.recompute_every
            ));
        }
        for (name, s) in
            [("shift_video", self.shift_video), ("shift_action", self.shift_action), ("shift_mcp", self.shift_mcp)]
        {
            if !(s.is_finite() && s > 0.0) {
                return bad(format!("{name} {s} must be a positive number"));
            }
        }
        if self.mcp_loss_weights.len() != model.mcp.depths {
            return bad(format!(
                "mcp_loss_weights has {} entries but the model has {} MCP depths",
                self.mcp_loss_weights.len(),
                model.mcp.depths
            ));
        }
        if !(0.0..=1.0).contains(&self.noisy_history_prob) {
            return bad(format!("noisy_history_prob {} is not in [0, 1]", self.noisy_history_prob));
        }
        if self.noisy_history_min_id >= self.num_train_timesteps {
            return bad(format!(
                "noisy_history_min_id {} must be below num_train_timesteps {}",
                self.noisy_history_min_id, self.num_train_timesteps
            ));
        }
        if self.chunk_size_min == 0 || self.chunk_size_min > self.chunk_size_max {
            return bad(format!(
                "chunk size range {}..={} is empty or starts at 0",
                self.chunk_size_min, self.chunk_size_max
            ));
        }
        if self.window_min == 0 || self.window_min > self.window_max {
            return bad(format!("window range {}..={} is empty or starts at 0", self.window_min, self.window_max));
        }
        if !(0.0..=1.0).contains(&self.text_dropout) {
            return bad(format!("text_dropout {} is not in [0, 1]", self.text_dropout));
        }
        if self.text_dropout > 0.0 && !model.has_text() {
            return bad(format!(
                "text_dropout {} needs text conditioning, but the model has text_dim = 0",
                self.text_dropout
            ));
        }
        if !self.action_channels.is_empty() {
            if !model.has_actions() {
                return bad(format!(
                    "action_channels {:?} given but the model is video-only (action_dim = 0)",
                    self.action_channels
                ));
            }
            if let Some(&c) = self.action_channels.iter().find(|&&c| c >= model.action_dim) {
                return bad(format!(
                    "action_channels names channel {c}, but actions have channels 0..{}",
                    model.action_dim
                ));
            }
            let mut seen = self.action_channels.clone();
            seen.sort_unstable();
            seen.dedup();
            if seen.len() != self.action_channels.len() {
                return bad(format!("action_channels {:?} has duplicates", self.action_channels));
            }
        }
        Ok(())
    }

    /// The baseline objective: the same with no MCP terms.
    pub fn without_mcp(&self) -> Self {
        Self { mcp_loss_weights: vec![], ..self.clone() }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_validate() {
        for name in ["tiny", "small", "wan5b"] {
            let m = ModelConfig::preset(name).unwrap();
            m.validate().unwrap();
            ObjectiveConfig::default().validate(&m).unwrap();
        }
        assert_eq!(ModelConfig::wan5b().head_dim(), 128);
        assert_eq!(ModelConfig::wan5b().patch_dim(), 192);
    }

    #[test]
    fn invalid_configs_name_the_numbers() {
        let mut m = ModelConfig::tiny();
        m.heads = 3;
        let e = m.validate().unwrap_err().to_string();
        assert!(e.contains("64") && e.contains('3'), "{e}");
        let mut m = ModelConfig::tiny();
        m.mcp.fusion_layers = vec![0, 9];
        let e = m.validate().unwrap_err().to_string();
        assert!(e.contains("layer 9"), "{e}");
        let e = ModelConfig::preset("huge").unwrap_err().to_string();
        assert!(e.contains("huge"), "{e}");
        let o = ObjectiveConfig { mcp_loss_weights: vec![1.0], ..Default::default() };
        let e = o.validate(&ModelConfig::tiny()).unwrap_err().to_string();
        assert!(e.contains("1 entries") && e.contains("3 MCP"), "{e}");
    }

    #[test]
    fn config_round_trips_and_rejects_unknown_fields() {
        let m = ModelConfig::small();
        let s = serde_json::to_string(&m).unwrap();
        assert_eq!(serde_json::from_str::<ModelConfig>(&s).unwrap(), m);
        assert!(serde_json::from_str::<ModelConfig>(r#"{"dimm": 3}"#).is_err());
    }
}
