//! `Linear` with bias, PyTorch layout (`weight: (out, in)`), Xavier-uniform
//! by default (Wan's init), or N(0, std) where the design asks for it.

use candle_core::{Result as CResult, Tensor};

use crate::error::Result;
use crate::params::{Init, ParamBuilder};

#[derive(Clone, Debug)]
pub struct Linear {
    pub weight: Tensor, // (out, in)
    pub bias: Tensor,   // (out,)
}

impl Linear {
    /// The weight and the bias.
    pub fn tensors(&self) -> [&Tensor; 2] {
        [&self.weight, &self.bias]
    }

    /// Xavier-uniform weight, zero bias.
    pub fn new(in_dim: usize, out_dim: usize, vb: &ParamBuilder) -> Result<Self> {
        Self::with_init(in_dim, out_dim, Init::XavierUniform, vb)
    }

    /// Weight from `init`, zero bias.
    pub fn with_init(in_dim: usize, out_dim: usize, init: Init, vb: &ParamBuilder) -> Result<Self> {
        let weight = vb.get(&[out_dim, in_dim], "weight", init)?;
        let bias = vb.get(&[out_dim], "bias", Init::Zeros)?;
        Ok(Self { weight, bias })
    }

    pub fn in_dim(&self) -> usize {
        self.weight.dims()[1]
    }

    pub fn out_dim(&self) -> usize {
        self.weight.dims()[0]
    }

    /// `x·Wᵀ + b` over the last dim of `x` (any leading dims): the input's
    /// reshape to 2-D (profiled apart: it copies a strided input), then
    /// [`crate::ops::linear`].
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        use crate::ops::profile::scope;
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("linear input has a last dim");
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let dev = x.device();
        let x2 = scope("linear_reshape", dev, || x.reshape((rows, in_dim)))?; // (N, in)
        let y = crate::ops::linear(&x2, &self.weight, &self.bias)?; // (N, out)
        let mut out_dims = dims;
        *out_dims.last_mut().unwrap() = self.out_dim();
        y.reshape(out_dims)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::ParamStore;
    use candle_core::{DType, Device};

    fn max_abs_err(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// The gradients of `sum(c ⊙ (x·Wᵀ + b))` against the explicit sums
    /// dW[o,i] = Σₙ c[n,o]·x[n,i], db = Σₙ c[n,·], dx = c·W, and W's
    /// gradient arrives contiguous in W's own (out, in) layout, as the
    /// optimizer's views need (the patched matmul backward of vendor/candle-core
    /// now builds it from `(cᵀ·x)`, not by copying a transposed `xᵀ·c`).
    #[test]
    fn gradients_match_explicit_sums_and_the_weight_gradient_is_contiguous() {
        let dev = Device::Cpu;
        let store = ParamStore::new();
        let lin = Linear::with_init(3, 4, Init::Normal(0.5), &ParamBuilder::init(&store, 7, DType::F32, &dev)).unwrap();
        let x = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1., (2, 5, 3), &dev).unwrap()).unwrap();
        let c = Tensor::randn(0f32, 1., (2, 5, 4), &dev).unwrap();
        let grads = (lin.forward(x.as_tensor()).unwrap() * &c).unwrap().sum_all().unwrap().backward().unwrap();
        let (x2, c2) = (x.as_tensor().reshape((10, 3)).unwrap(), c.reshape((10, 4)).unwrap());
        let (xv, cv) = (x2.to_vec2::<f32>().unwrap(), c2.to_vec2::<f32>().unwrap());
        let dw = grads.get(&lin.weight).expect("weight gradient");
        assert!(dw.is_contiguous(), "weight gradient layout {:?}", dw.layout());
        let dwv = dw.to_vec2::<f32>().unwrap();
        for o in 0..4 {
            for i in 0..3 {
                let want: f32 = (0..10).map(|n| cv[n][o] * xv[n][i]).sum();
                assert!((dwv[o][i] - want).abs() < 1e-5, "dW[{o},{i}] = {} vs {want}", dwv[o][i]);
            }
        }
        let db = grads.get(&lin.bias).expect("bias gradient").to_vec1::<f32>().unwrap();
        let want_db = c2.sum(0).unwrap().to_vec1::<f32>().unwrap();
        assert!(db.iter().zip(&want_db).all(|(a, b)| (a - b).abs() < 1e-5), "{db:?} vs {want_db:?}");
        let dx = grads.get(x.as_tensor()).expect("input gradient");
        let want_dx = c.broadcast_matmul(&lin.weight).unwrap();
        let err = max_abs_err(dx, &want_dx);
        assert!(err < 1e-5, "dx max abs error {err}");
    }

    /// One transposed view `wᵀ` used by two matmuls (its gradient is
    /// accumulated, strided on the first and added on the second), and one
    /// weight used by two Linear calls: W's gradient is the sum of both
    /// products either way.
    #[test]
    fn a_weight_used_twice_accumulates_both_gradients() {
        let dev = Device::Cpu;
        let w = candle_core::Var::from_tensor(&Tensor::randn(0f32, 1., (4, 3), &dev).unwrap()).unwrap();
        let (a, b) = (Tensor::randn(0f32, 1., (5, 3), &dev).unwrap(), Tensor::randn(0f32, 1., (6, 3), &dev).unwrap());
        let (ca, cb) = (Tensor::randn(0f32, 1., (5, 4), &dev).unwrap(), Tensor::randn(0f32, 1., (6, 4), &dev).unwrap());
        let want = (ca.t().unwrap().matmul(&a).unwrap() + cb.t().unwrap().matmul(&b).unwrap()).unwrap();
        let loss = |wt_a: &Tensor, wt_b: &Tensor| {
            let la = (a.matmul(wt_a).unwrap() * &ca).unwrap().sum_all().unwrap();
            let lb = (b.matmul(wt_b).unwrap() * &cb).unwrap().sum_all().unwrap();
            (la + lb).unwrap()
        };
        let wt = w.as_tensor().t().unwrap();
        let shared = loss(&wt, &wt).backward().unwrap();
        let separate = loss(&w.as_tensor().t().unwrap(), &w.as_tensor().t().unwrap()).backward().unwrap();
        for (what, g) in [("shared wᵀ", &shared), ("two wᵀ views", &separate)] {
            let dw = g.get(w.as_tensor()).expect("weight gradient");
            assert!(dw.is_contiguous(), "{what}: layout {:?}", dw.layout());
            let err = max_abs_err(dw, &want);
            assert!(err < 1e-5, "{what}: max abs error {err}");
        }
    }
}
