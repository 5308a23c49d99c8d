//! The network: Wan-style DiT backbone, heads and (optionally) the MCP chain.
//!
//! Struct fields are checkpoint names (LingBot-VA / Next Forcing's
//! `WanTransformer3DModel`); see `WEIGHTS.md` for the full tree.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use candle_core::{DType, Device, Result as CResult, Tensor};

use crate::config::ModelConfig;
use crate::error::{expect_shape, ModelError, Result};
use crate::layers::{patchify, ConditionEmbedder, Head, Linear, WanBlock};
use crate::mcp::McpChain;
use crate::params::{ParamBuilder, ParamStore};
use crate::recompute::BlockGather;

#[derive(Clone)]
pub struct WanModel {
    pub cfg: ModelConfig,
    /// Video patch embedding, Linear(C·ph·pw → D): the shared "Embed" of Eq. 6.
    pub patch_embedding_mlp: Linear,
    /// Action embedding, Linear(action_dim → D), one token per action vector.
    pub action_embedder: Option<Linear>,
    /// Video time embedder (+ text projection).
    pub condition_embedder: ConditionEmbedder,
    /// Action time embedder.
    pub condition_embedder_action: Option<ConditionEmbedder>,
    pub blocks: Vec<WanBlock>,
    pub head: Head,
    pub mcp: Option<McpChain>,
    /// All parameters, by name.
    pub params: ParamStore,
    /// The null text embedding `(L_text, text_dim)`, f32 (not a parameter):
    /// what text dropout puts in place of a sample's text, and what CFG's
    /// unconditional branch sees. None = zeros (see [`Self::with_null_text`]).
    pub null_text: Option<Tensor>,
    /// Where the blocks' parameters come from when this rank holds only a
    /// shard of them (`parallel.shard = "full"`, [`Self::view`]): the
    /// blocks' own tensors are then shape-only placeholders.
    pub gather: Option<Arc<dyn BlockGather>>,
}

impl std::fmt::Debug for WanModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WanModel")
            .field("cfg", &self.cfg)
            .field("params", &self.params)
            .field("gathered_blocks", &self.gather.is_some())
            .finish_non_exhaustive()
    }
}

impl WanModel {
    /// Builds the network from `vb`. With fresh init and
    /// `mcp.init_from_backbone`, each depth's blocks are copies of the main
    /// model's last `blocks_per_depth` blocks.
    pub fn new(cfg: &ModelConfig, vb: &ParamBuilder, params: &ParamStore) -> Result<Self> {
        cfg.validate()?;
        let d = cfg.dim;
        let text_dim = cfg.has_text().then_some(cfg.text_dim);
        let patch_embedding_mlp = Linear::new(cfg.patch_dim(), d, &vb.pp("patch_embedding_mlp"))?;
        let condition_embedder = ConditionEmbedder::new(cfg.freq_dim, d, text_dim, &vb.pp("condition_embedder"))?;
        let (action_embedder, condition_embedder_action) = if cfg.has_actions() {
            (
                Some(Linear::new(cfg.action_dim, d, &vb.pp("action_embedder"))?),
                Some(ConditionEmbedder::new(cfg.freq_dim, d, None, &vb.pp("condition_embedder_action"))?),
            )
        } else {
            (None, None)
        };
        let blocks = (0..cfg.layers)
            .map(|i| WanBlock::new(d, cfg.ffn_dim, cfg.heads, cfg.eps, cfg.has_text(), &vb.pp("blocks").pp(i)))
            .collect::<Result<Vec<_>>>()?;
        let action_dim = cfg.has_actions().then_some(cfg.action_dim);
        let head = Head::new(d, cfg.patch_dim(), action_dim, cfg.head_init_std, cfg.eps, vb)?;
        let mcp = if cfg.mcp_enabled() { Some(McpChain::new(cfg, vb)?) } else { None };
        let model = Self {
            cfg: cfg.clone(),
            patch_embedding_mlp,
            action_embedder,
            condition_embedder,
            condition_embedder_action,
            blocks,
            head,
            mcp,
            params: params.clone(),
            null_text: None,
            gather: None,
        };
        if model.mcp.is_some() && cfg.mcp.init_from_backbone && !vb.is_loading() {
            model.copy_backbone_into_mcp()?;
        }
        Ok(model)
    }

    /// Sets every MCP depth's blocks to copies of the main model's last
    /// `blocks_per_depth` blocks (`mcp_blocks.{k}.{j}` ← `blocks.{L−n+j}`), as
    /// they are now: at fresh init, and again after a backbone is loaded
    /// (`[init] from`), so that the depths start from the *loaded* blocks.
    /// Nothing to do without MCP.
    pub fn copy_backbone_into_mcp(&self) -> Result<()> {
        if self.mcp.is_none() {
            return Ok(());
        }
        let (cfg, nb) = (&self.cfg, self.cfg.mcp.blocks_per_depth);
        for k in 0..cfg.mcp.depths {
            for j in 0..nb {
                self.params.copy_prefix(&format!("blocks.{}", cfg.layers - nb + j), &format!("mcp_blocks.{k}.{j}"))?;
            }
        }
        Ok(())
    }

    /// The same model with `null` as its null text embedding:
    /// `(L_text, text_dim)` or `(1, L_text, text_dim)`, finite, kept in f32.
    pub fn with_null_text(mut self, null: &Tensor) -> Result<Self> {
        if !self.cfg.has_text() {
            return Err(ModelError::Input(
                "a null text embedding was given but the model has no text conditioning (text_dim = 0)".into(),
            ));
        }
        let null = if null.rank() == 3 && null.dims()[0] == 1 { null.squeeze(0)? } else { null.clone() };
        expect_shape("null_text", null.dims(), &[self.cfg.text_len, self.cfg.text_dim])?;
        let null = null.to_dtype(DType::F32)?.to_device(&Device::Cpu)?;
        let values = null.flatten_all()?.to_vec1::<f32>()?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!("null_text: value {} at flat index {i} is not finite", values[i])));
        }
        self.null_text = Some(null);
        Ok(self)
    }

    /// The null text embedding `(L_text, text_dim)` f32 on CPU: the one set
    /// by [`Self::with_null_text`], else zeros.
    pub fn null_text_embedding(&self) -> Result<Tensor> {
        match &self.null_text {
            Some(t) => Ok(t.clone()),
            None => Ok(Tensor::zeros((self.cfg.text_len, self.cfg.text_dim), DType::F32, &Device::Cpu)?),
        }
    }

    /// The model's structure with shape-only parameters (one value each,
    /// `ParamBuilder::meta`): the same names and shapes as [`Self::init`],
    /// what a rank of a fully sharded run keeps between steps besides its
    /// shards. Never computed with.
    pub fn skeleton(cfg: &ModelConfig, dtype: DType, device: &Device) -> Result<Self> {
        let params = ParamStore::new();
        let vb = ParamBuilder::meta(&params, dtype, device);
        Self::new(cfg, &vb, &params)
    }

    /// The model over `tensors` (every parameter by name, each a variable
    /// of `dtype` on `device`, used as it is: no copy), its blocks'
    /// parameters gathered by `gather` per use: one step's view of a fully
    /// sharded model (the blocks' entries in `tensors` are placeholders).
    pub fn view(
        cfg: &ModelConfig,
        tensors: HashMap<String, Tensor>,
        dtype: DType,
        device: &Device,
        gather: Arc<dyn BlockGather>,
    ) -> Result<Self> {
        let params = ParamStore::new();
        let vb = ParamBuilder::load(&params, tensors, dtype, device);
        let mut model = Self::new(cfg, &vb, &params)?;
        model.gather = Some(gather);
        Ok(model)
    }

    /// Fresh model with seeded, name-keyed init.
    pub fn init(cfg: &ModelConfig, seed: u64, dtype: DType, device: &Device) -> Result<Self> {
        let params = ParamStore::new();
        let vb = ParamBuilder::init(&params, seed, dtype, device);
        Self::new(cfg, &vb, &params)
    }

    /// Model loaded from a safetensors file; every tensor must be present
    /// with its shape, and none may be left over.
    pub fn load(cfg: &ModelConfig, path: &Path, dtype: DType, device: &Device) -> Result<Self> {
        let params = ParamStore::new();
        let vb = ParamBuilder::load_safetensors(&params, path, dtype, device)?;
        let model = Self::new(cfg, &vb, &params)?;
        let unused = vb.unused_tensors();
        if !unused.is_empty() {
            return Err(ModelError::UnexpectedTensors(unused));
        }
        Ok(model)
    }

    pub fn device(&self) -> &Device {
        self.patch_embedding_mlp.weight.device()
    }

    pub fn dtype(&self) -> DType {
        self.patch_embedding_mlp.weight.dtype()
    }

    /// Parameters of the main model (everything outside the MCP modules).
    pub fn main_param_count(&self) -> usize {
        self.params.num_elements() - self.mcp_param_count()
    }

    pub fn mcp_param_count(&self) -> usize {
        self.params.num_elements_with_prefix("mcp_")
    }

    /// `(B, C, F, H, W)` latents → `(B, F·h·w, D)` tokens.
    pub fn embed_video(&self, x: &Tensor) -> CResult<Tensor> {
        let p = &self.cfg.patch;
        let tokens = patchify(&x.to_dtype(self.dtype())?, p[1], p[2])?;
        self.patch_embedding_mlp.forward(&tokens)
    }

    /// `(B, F, A, action_dim)` actions → `(B, F·A, D)` tokens.
    pub fn embed_actions(&self, a: &Tensor) -> Result<Tensor> {
        let emb = self
            .action_embedder
            .as_ref()
            .ok_or_else(|| ModelError::Input("actions given to a video-only model (action_dim = 0)".into()))?;
        let (b, f, n, ad) = a.dims4()?;
        Ok(emb.forward(&a.to_dtype(self.dtype())?.reshape((b, f * n, ad))?)?)
    }

    /// Projected text `(B, L_text, D)`, or None for a model without text.
    pub fn project_text(&self, text: Option<&Tensor>) -> Result<Option<Tensor>> {
        match (&self.condition_embedder.text_embedder, text) {
            (Some(p), Some(t)) => {
                let (b, l, d) = t.dims3()?;
                expect_shape("batch.text", t.dims(), &[b, self.cfg.text_len, self.cfg.text_dim])?;
                let _ = (l, d);
                Ok(Some(p.forward(&t.to_dtype(self.dtype())?)?))
            }
            (Some(_), None) => Err(ModelError::Input(format!(
                "the model has text conditioning (text_dim = {}) but the batch has no text embedding",
                self.cfg.text_dim
            ))),
            (None, Some(_)) => Err(ModelError::Input(
                "the batch has a text embedding but the model has no text conditioning (text_dim = 0)".into(),
            )),
            (None, None) => Ok(None),
        }
    }
}
