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

    /// `x·Wᵀ + b` over the last dim of `x` (any leading dims). Profiled as
    /// three primitives (the input's reshape, which copies a strided input;
    /// the matmul; the bias add), so a profile tells the GEMMs from the
    /// elementwise work around them.
    pub fn forward(&self, x: &Tensor) -> CResult<Tensor> {
        use crate::ops::profile::scope;
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("linear input has a last dim");
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let dev = x.device();
        let x2 = scope("linear_reshape", dev, || x.reshape((rows, in_dim)))?; // (N, in)
        let y = scope("linear_matmul", dev, || x2.matmul(&self.weight.t()?))?;
        let y = scope("linear_bias", dev, || crate::ops::bias_add(&y, &self.bias))?; // (N, out)
        let mut out_dims = dims;
        *out_dims.last_mut().unwrap() = self.out_dim();
        y.reshape(out_dims)
    }
}
