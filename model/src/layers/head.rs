//! Output heads: `LN(x)·(1+scale)+shift` with `(shift, scale) = table(2, D) +
//! temb` (one table shared by both heads, each stream with its own `temb`),
//! then `proj_out` (video, D → C·ph·pw) or `action_proj_out` (D → action_dim).
//! The tensors sit at the checkpoint's top level (`scale_shift_table`,
//! `proj_out`, `action_proj_out`), as in LingBot-VA.

use candle_core::{DType, Result as CResult, Tensor};

use super::linear::Linear;
use crate::error::Result;
use crate::ops;
use crate::params::{Init, ParamBuilder};

#[derive(Clone, Debug)]
pub struct Head {
    pub scale_shift_table: Tensor, // (1, 2, D)
    pub proj_out: Linear,
    pub action_proj_out: Option<Linear>,
    eps: f64,
}

impl Head {
    /// `vb` is the model root. `head_std`: std of the small random init of
    /// the projection weights.
    pub fn new(
        dim: usize,
        patch_dim: usize,
        action_dim: Option<usize>,
        head_std: f64,
        eps: f64,
        vb: &ParamBuilder,
    ) -> Result<Self> {
        Ok(Self {
            scale_shift_table: vb.get(&[1, 2, dim], "scale_shift_table", Init::Normal(1.0 / (dim as f64).sqrt()))?,
            proj_out: Linear::with_init(dim, patch_dim, Init::Normal(head_std), &vb.pp("proj_out"))?,
            action_proj_out: match action_dim {
                Some(a) => Some(Linear::with_init(dim, a, Init::Normal(head_std), &vb.pp("action_proj_out"))?),
                None => None,
            },
            eps,
        })
    }

    /// Head norm + modulation of `x (B, N, D)` with `temb (B, N, D)`.
    fn modulate(&self, x: &Tensor, temb: &Tensor) -> CResult<Tensor> {
        let d = self.scale_shift_table.dims()[2];
        let table = self.scale_shift_table.to_dtype(DType::F32)?;
        let temb = temb.to_dtype(DType::F32)?;
        let shift = temb.broadcast_add(&table.narrow(1, 0, 1)?.reshape((1, 1, d))?)?;
        let scale = temb.broadcast_add(&table.narrow(1, 1, 1)?.reshape((1, 1, d))?)?;
        ops::ln_modulate(x, &shift, &scale, self.eps)
    }

    /// Video velocity tokens `(B, N, C·ph·pw)`.
    pub fn video(&self, x: &Tensor, temb: &Tensor) -> CResult<Tensor> {
        self.proj_out.forward(&self.modulate(x, temb)?)
    }

    /// Action velocity tokens `(B, N, action_dim)`.
    pub fn action(&self, x: &Tensor, temb: &Tensor) -> CResult<Tensor> {
        let proj = self
            .action_proj_out
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("action head requested on a video-only model".into()))?;
        proj.forward(&self.modulate(x, temb)?)
    }
}
