//! Output heads: `LN(x)·(1+scale)+shift` with `(shift, scale) = table(2, D) +
//! temb` (one table shared by both heads, each stream with its own `temb`),
//! then `proj_out` (video, D → C·ph·pw) or `action_proj_out` (D → action_dim).
//! The tensors sit at the checkpoint's top level (`scale_shift_table`,
//! `proj_out`, `action_proj_out`), as in LingBot-VA.

use std::sync::Arc;

use candle_core::{DType, Result as CResult, Tensor};

use super::linear::Linear;
use super::modulation::{BlockMod, GroupMap};
use crate::error::Result;
use crate::ops;
use crate::params::{Init, ParamBuilder};

/// A stream's time embedding as the head reads it: one row per group of
/// tokens (a latent frame's in training, a chunk's in a rollout), `temb (B,
/// G, D)`, and the tokens of each group (the blocks' [`GroupMap`]).
#[derive(Clone, Debug)]
pub struct HeadTime {
    pub temb: Tensor,
    pub groups: Arc<GroupMap>,
}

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

    /// Head norm + modulation of `x (B, N, D)`: `(shift, scale) = table +
    /// temb` per group of tokens, one fused LN-modulate on CUDA (as the
    /// blocks' norms), the composite f32 ops elsewhere.
    fn modulate(&self, x: &Tensor, t: &HeadTime) -> CResult<Tensor> {
        let table = self.scale_shift_table.to_dtype(DType::F32)?.unsqueeze(0)?; // (1, 1, 2, D)
        let e = t.temb.to_dtype(DType::F32)?.unsqueeze(2)?.broadcast_add(&table)?.contiguous()?; // (B, G, 2, D)
        ops::ln_modulate_mod(x, &BlockMod::from_e(e, t.groups.clone()), 0, 1, self.eps)
    }

    /// Video velocity tokens `(B, N, C·ph·pw)`.
    pub fn video(&self, x: &Tensor, t: &HeadTime) -> CResult<Tensor> {
        self.proj_out.forward(&self.modulate(x, t)?)
    }

    /// Action velocity tokens `(B, N, action_dim)`.
    pub fn action(&self, x: &Tensor, t: &HeadTime) -> CResult<Tensor> {
        let proj = self
            .action_proj_out
            .as_ref()
            .ok_or_else(|| candle_core::Error::Msg("action head requested on a video-only model".into()))?;
        proj.forward(&self.modulate(x, t)?)
    }
}

#[cfg(test)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::params::ParamStore;

    /// The head's modulation per group of tokens (a frame's) equals the
    /// per-token formula it replaced — `temb` expanded to every token, then
    /// `LN(x)·(1 + temb + table₁) + temb + table₀` — bit for bit on the CPU,
    /// and its gradient reaches `temb` and the table (summed over each
    /// frame's tokens) within float rounding of that formula's.
    #[test]
    fn grouped_modulation_equals_the_per_token_formula() {
        let dev = Device::Cpu;
        let store = ParamStore::new();
        let (b, f, pf, d) = (2, 3, 5, 8);
        let head = Head::new(d, 4, None, 0.1, 1e-6, &ParamBuilder::init(&store, 3, DType::F32, &dev)).unwrap();
        let x = Tensor::randn(0f32, 1., (b, f * pf, d), &dev).unwrap();
        let temb = Var::from_tensor(&Tensor::randn(0f32, 1., (b, f, d), &dev).unwrap()).unwrap();
        let t = HeadTime { temb: temb.as_tensor().clone(), groups: GroupMap::new(vec![pf; f], &dev) };
        let got = head.modulate(&x, &t).unwrap();
        // the per-token formula, as the head computed it before
        let per_token = temb
            .as_tensor()
            .unsqueeze(2)
            .unwrap()
            .broadcast_as((b, f, pf, d))
            .unwrap()
            .reshape((b, f * pf, d))
            .unwrap();
        let table = &head.scale_shift_table;
        let shift = per_token.broadcast_add(&table.narrow(1, 0, 1).unwrap().reshape((1, 1, d)).unwrap()).unwrap();
        let scale = per_token.broadcast_add(&table.narrow(1, 1, 1).unwrap().reshape((1, 1, d)).unwrap()).unwrap();
        let want = ops::ln_modulate(&x, &shift, &scale, 1e-6).unwrap();
        let diff = (&got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert_eq!(diff, 0.0, "grouped against per-token modulation");
        let c = Tensor::randn(0f32, 1., (b, f * pf, d), &dev).unwrap();
        let g1 = (got * &c).unwrap().sum_all().unwrap().backward().unwrap();
        let g2 = (want * &c).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [temb.as_tensor(), table] {
            let (a, e) = (g1.get(v).expect("a gradient"), g2.get(v).expect("a gradient"));
            let err = (a - e).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-5, "gradient differs by {err}");
        }
    }
}
