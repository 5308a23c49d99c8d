//! Hot primitives, each one function with a differentiable composite
//! implementation (DESIGN §3, "Hot primitives live in one place").
//!
//! Layers call only these, so that a fused CUDA kernel can later replace a
//! primitive here and nowhere else. None of them uses candle-nn's fused ops
//! (`softmax_last_dim`, `rms_norm`, `layer_norm`, `rope*`, `sdpa`), which have
//! no backward and would silently cut gradients.

use candle_core::{DType, Result, Tensor, D};

/// Forward-time accounting per primitive: when enabled (benchmarks only),
/// each primitive synchronises the device around itself and adds its wall
/// time under its name. Off by default, and then free (one atomic load).
pub mod profile {
    use std::collections::BTreeMap;
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Mutex;
    use std::time::Instant;

    use candle_core::{Device, Result};

    static ENABLED: AtomicBool = AtomicBool::new(false);
    thread_local! {
        /// Nesting depth: a primitive called inside another is counted in the outer one only.
        static DEPTH: std::cell::Cell<u32> = const { std::cell::Cell::new(0) };
    }
    static TABLE: Mutex<BTreeMap<&'static str, (u64, f64)>> = Mutex::new(BTreeMap::new());

    pub fn enable(on: bool) {
        ENABLED.store(on, Ordering::SeqCst);
    }

    pub fn enabled() -> bool {
        ENABLED.load(Ordering::Relaxed)
    }

    /// Runs `f` as primitive `name`, timed when profiling is on.
    pub fn scope<T>(name: &'static str, dev: &Device, f: impl FnOnce() -> Result<T>) -> Result<T> {
        if !enabled() || DEPTH.with(|d| d.get()) > 0 {
            return f();
        }
        dev.synchronize()?;
        let t0 = Instant::now();
        DEPTH.with(|d| d.set(1));
        let r = f();
        DEPTH.with(|d| d.set(0));
        let r = r?;
        dev.synchronize()?;
        let dt = t0.elapsed().as_secs_f64();
        let mut t = TABLE.lock().unwrap_or_else(|p| p.into_inner());
        let e = t.entry(name).or_insert((0, 0.0));
        e.0 += 1;
        e.1 += dt;
        Ok(r)
    }

    /// (name, calls, seconds) since the last `take`, and reset.
    pub fn take() -> Vec<(&'static str, u64, f64)> {
        let mut t = TABLE.lock().unwrap_or_else(|p| p.into_inner());
        let out = t.iter().map(|(k, (n, s))| (*k, *n, *s)).collect();
        t.clear();
        out
    }
}

/// LayerNorm over the last dim without affine, computed in f32 (Wan's
/// `FP32LayerNorm`). Returns f32.
pub fn layer_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
    profile::scope("layer_norm", x.device(), || {
        let x = x.to_dtype(DType::F32)?;
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_mul(&(var + eps)?.sqrt()?.recip()?)
    })
}

/// Affine LayerNorm (the cross-attention `norm2`), in f32, cast back to x's dtype.
pub fn layer_norm_affine(x: &Tensor, weight: &Tensor, bias: &Tensor, eps: f64) -> Result<Tensor> {
    layer_norm_affine_packed(x, &AffinePacked::new(weight, bias, x.dims()[0])?, eps)
}

/// An affine LayerNorm's weight and bias in the form its computation reads:
/// f32, and on CUDA the fused LN-modulate kernel's modulation `(B, 1, 6, D)`
/// (shift = bias, scale = weight − 1: `LN(x)·w + b`). Training builds it in
/// every call (the parameters change, gradients flow through it); a rollout
/// builds it once per block ([`crate::layers::BlockConsts`]), so its passes
/// do not cast and pack the same parameters again.
#[derive(Clone, Debug)]
pub struct AffinePacked {
    weight: Tensor,
    bias: Tensor,
    /// The kernel's modulation for `batch` rows (CUDA with fused kernels).
    #[cfg_attr(not(feature = "cuda"), allow(dead_code))]
    e: Option<Tensor>,
    #[cfg_attr(not(feature = "cuda"), allow(dead_code))]
    batch: usize,
}

impl AffinePacked {
    pub fn new(weight: &Tensor, bias: &Tensor, batch: usize) -> Result<Self> {
        let (weight, bias) = (weight.to_dtype(DType::F32)?, bias.to_dtype(DType::F32)?);
        #[allow(unused_mut)]
        let mut e = None;
        #[cfg(feature = "cuda")]
        if crate::cuda::enabled_for(&weight) {
            let d = weight.dims1()?;
            let z = Tensor::zeros(4 * d, DType::F32, weight.device())?;
            e = Some(
                Tensor::cat(&[&bias, &(&weight - 1.0)?, &z], 0)?
                    .reshape((1, 1, 6, d))?
                    .broadcast_as((batch, 1, 6, d))?
                    .contiguous()?,
            );
        }
        Ok(Self { weight, bias, e, batch })
    }
}

/// [`layer_norm_affine`] with its parameters packed once.
pub fn layer_norm_affine_packed(x: &Tensor, p: &AffinePacked, eps: f64) -> Result<Tensor> {
    profile::scope("layer_norm_affine", x.device(), || {
        #[cfg(feature = "cuda")]
        if let (true, Some(e), 3) = (crate::cuda::enabled_for(x), &p.e, x.rank()) {
            let (b, l, _) = x.dims3()?;
            if b != p.batch {
                candle_core::bail!("layer_norm_affine: packed for {} rows, x has {b}", p.batch);
            }
            let op = crate::cuda::fused::LnMod::new(0, 1, eps, l, one_group_index(x.device(), l)?);
            return x.contiguous()?.apply_op2(e, op);
        }
        let y = layer_norm(x, eps)?;
        let y = y.broadcast_mul(&p.weight)?.broadcast_add(&p.bias)?;
        y.to_dtype(x.dtype())
    })
}

/// The group index of one group spanning `l` tokens on `dev`, uploaded once
/// per (device, length) and shared afterwards (the affine LayerNorm of every
/// block of every pass reads it).
#[cfg(feature = "cuda")]
fn one_group_index(dev: &candle_core::Device, l: usize) -> Result<crate::cuda::fused::GroupIndex> {
    use std::sync::Mutex;
    static CACHE: Mutex<Vec<(candle_core::Device, usize, crate::cuda::fused::GroupIndex)>> = Mutex::new(Vec::new());
    let mut c = CACHE.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((_, _, idx)) = c.iter().find(|(d, n, _)| *n == l && d.same_device(dev)) {
        return Ok(idx.clone());
    }
    let groups = crate::layers::GroupMap::new(vec![l], dev);
    let idx = crate::cuda::fused::GroupIndex {
        row_group: groups.row_group()?.clone(),
        group_start: groups.group_start()?.clone(),
        groups: 1,
    };
    if c.len() >= 64 {
        c.remove(0); // a bounded cache: sequence lengths of one run are few
    }
    c.push((dev.clone(), l, idx.clone()));
    Ok(idx)
}

/// adaLN modulation: `LN(x)·(1+scale)+shift`, LN in f32, result in x's dtype.
/// `shift`/`scale` broadcast against x (per token: `(B, L, D)`).
pub fn ln_modulate(x: &Tensor, shift: &Tensor, scale: &Tensor, eps: f64) -> Result<Tensor> {
    profile::scope("ln_modulate", x.device(), || {
        let y = layer_norm(x, eps)?;
        let scale = (scale.to_dtype(DType::F32)? + 1.0)?;
        let y = y.broadcast_mul(&scale)?.broadcast_add(&shift.to_dtype(DType::F32)?)?;
        y.to_dtype(x.dtype())
    })
}

/// Gated residual `x + gate·y`, in f32 as Wan does, result in x's dtype.
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    profile::scope("gated_residual", x.device(), || {
        let out = x
            .to_dtype(DType::F32)?
            .broadcast_add(&y.to_dtype(DType::F32)?.broadcast_mul(&gate.to_dtype(DType::F32)?)?)?;
        out.to_dtype(x.dtype())
    })
}

/// RMSNorm over the last dim with a weight, in f32, result in x's dtype.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> Result<Tensor> {
    profile::scope("rms_norm", x.device(), || {
        let x32 = x.to_dtype(DType::F32)?;
        let ms = x32.sqr()?.mean_keepdim(D::Minus1)?;
        let y = x32.broadcast_mul(&(ms + eps)?.sqrt()?.recip()?)?;
        y.broadcast_mul(&weight.to_dtype(DType::F32)?)?.to_dtype(x.dtype())
    })
}

/// Rotary embedding on interleaved pairs `(x[2i], x[2i+1])` (Wan's complex
/// product): `x` is `(B, L, H, Dh)`, `cos`/`sin` are `(L, Dh/2)`.
pub fn rope_interleaved(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    profile::scope("rope", x.device(), || {
        let (b, l, h, dh) = x.dims4()?;
        let half = dh / 2;
        let xp = x.reshape((b, l, h, half, 2))?; // (B, L, H, Dh/2, 2)
        let x0 = xp.narrow(4, 0, 1)?;
        let x1 = xp.narrow(4, 1, 1)?;
        let cos = cos.to_dtype(x.dtype())?.reshape((1, l, 1, half, 1))?;
        let sin = sin.to_dtype(x.dtype())?.reshape((1, l, 1, half, 1))?;
        let r0 = (x0.broadcast_mul(&cos)? - x1.broadcast_mul(&sin)?)?;
        let r1 = (x0.broadcast_mul(&sin)? + x1.broadcast_mul(&cos)?)?;
        Tensor::cat(&[r0, r1], 4)?.reshape((b, l, h, dh)) // (B, L, H, Dh)
    })
}

/// GELU, tanh approximation (candle's `gelu` is the tanh form and has a backward).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    profile::scope("gelu_tanh", x.device(), || {
        #[cfg(feature = "cuda")]
        if crate::cuda::enabled_for(x) {
            return x.contiguous()?.apply_op1(crate::cuda::fused::Gelu);
        }
        x.gelu()
    })
}

/// `y + b`, the bias `b (D,)` broadcast over the rows of `y (…, D)` (the
/// Linear's bias; the Linear profiles it as `linear_bias`). On CUDA one fused
/// pass, backward with a fixed-order f32 column sum (`cuda::fused::BiasAdd`).
pub fn bias_add(y: &Tensor, b: &Tensor) -> Result<Tensor> {
    #[cfg(feature = "cuda")]
    if crate::cuda::enabled_for(y) && y.dtype() == b.dtype() {
        return y.contiguous()?.apply_op2(b, crate::cuda::fused::BiasAdd);
    }
    y.broadcast_add(b)
}

/// The Linear `x·Wᵀ + b`, `x (N, in)`, `W (out, in)`, `b (out,)`: candle's
/// matmul, then [`bias_add`], each profiled apart so a profile tells the
/// GEMMs from the bias pass. On CUDA in bf16 (unless `NF_LINEAR_LT=0`): one
/// cuBLASLt GEMM with the bias in its epilogue (`cuda::gemm::LinearBias`;
/// measured in bench/results/LOG.md).
pub fn linear(x: &Tensor, w: &Tensor, b: &Tensor) -> Result<Tensor> {
    #[cfg(feature = "cuda")]
    if crate::cuda::enabled_for(x)
        && crate::cuda::linear_lt_enabled()
        && crate::cuda::gemm::LinearBias::accepts(x, w, b)
    {
        return profile::scope("linear_lt", x.device(), || {
            x.contiguous()?.apply_op3(w, b, crate::cuda::gemm::LinearBias)
        });
    }
    let y = profile::scope("linear_matmul", x.device(), || x.matmul(&w.t()?))?;
    profile::scope("linear_bias", x.device(), || bias_add(&y, b))
}

/// Numerically stable softmax over the last dim. The row max is a constant
/// shift (softmax is invariant to it), so it is detached.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    let max = x.max_keepdim(D::Minus1)?.detach();
    let e = x.broadcast_sub(&max)?.exp()?;
    let s = e.sum_keepdim(D::Minus1)?;
    e.broadcast_div(&s)
}

/// Scaled dot-product attention with an optional additive mask.
/// `q`: `(B, H, Lq, Dh)`, `k`/`v`: `(B, H, Lk, Dh)`, `mask`: `(Lq, Lk)` with
/// 0 (allowed) and −∞ (masked). Scores and softmax in f32. Returns `(B, H, Lq, Dh)`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>) -> Result<Tensor> {
    profile::scope("attention", q.device(), || {
        let dh = q.dim(D::Minus1)?;
        let scale = 1.0 / (dh as f64).sqrt();
        let scores = (q.contiguous()?.matmul(&k.contiguous()?.t()?)? * scale)?; // (B, H, Lq, Lk)
        let scores = scores.to_dtype(DType::F32)?;
        let scores = match mask {
            Some(m) => scores.broadcast_add(m)?,
            None => scores,
        };
        let p = softmax_last_dim(&scores)?.to_dtype(v.dtype())?;
        p.matmul(&v.contiguous()?)
    })
}

/// `Σ weight·(pred−target)² / count`: the weighted MSE of the flow-matching
/// objective. `weight` broadcasts against `pred` (per frame, with padded
/// frames at 0); `count` is the number of valid elements. Computed in f32.
pub fn weighted_mse(pred: &Tensor, target: &Tensor, weight: &Tensor, count: f64) -> Result<Tensor> {
    profile::scope("weighted_mse", pred.device(), || {
        let d = (pred.to_dtype(DType::F32)? - target.to_dtype(DType::F32)?)?;
        let s = d.sqr()?.broadcast_mul(&weight.to_dtype(DType::F32)?)?.sum_all()?;
        s / count
    })
}

// ---------------------------------------------------------------- fused-first primitives
// The training path calls these: on CUDA they run the fused kernels of
// `crate::cuda` (unless NF_FUSED=0), elsewhere the composites above.

use crate::layers::{BlockMod, RopeTable};
use crate::mask::AttnMask;

#[cfg(feature = "cuda")]
fn group_index(e: &BlockMod) -> Result<crate::cuda::fused::GroupIndex> {
    Ok(crate::cuda::fused::GroupIndex {
        row_group: e.groups.row_group()?.clone(),
        group_start: e.groups.group_start()?.clone(),
        groups: e.groups.groups(),
    })
}

/// adaLN with a block's compact modulation: `LN(x)·(1+e[isc])+e[ish]`, x `(B, L, D)`.
pub fn ln_modulate_mod(x: &Tensor, e: &BlockMod, ish: usize, isc: usize, eps: f64) -> Result<Tensor> {
    #[cfg(feature = "cuda")]
    if crate::cuda::enabled_for(x) {
        return profile::scope("ln_modulate", x.device(), || {
            let op = crate::cuda::fused::LnMod::new(ish, isc, eps, x.dims()[1], group_index(e)?);
            x.contiguous()?.apply_op2(&six_slots(&e.e)?, op)
        });
    }
    ln_modulate(x, &e.slot(ish)?, &e.slot(isc)?, eps)
}

/// `e (B, G, S, D)` with its slots padded by zeros to the six the fused
/// modulation kernels index (the head's modulation has two).
#[cfg(feature = "cuda")]
fn six_slots(e: &Tensor) -> Result<Tensor> {
    let (b, g, s, d) = e.dims4()?;
    match s {
        6 => Ok(e.clone()),
        1..6 => Tensor::cat(&[e, &Tensor::zeros((b, g, 6 - s, d), e.dtype(), e.device())?], 2)?.contiguous(),
        _ => candle_core::bail!("a modulation of {s} slots (the fused kernels index at most 6)"),
    }
}

/// `x + y·e[ig]` with a block's compact modulation.
pub fn gated_residual_mod(x: &Tensor, y: &Tensor, e: &BlockMod, ig: usize) -> Result<Tensor> {
    #[cfg(feature = "cuda")]
    if crate::cuda::enabled_for(x) {
        return profile::scope("gated_residual", x.device(), || {
            let op = crate::cuda::fused::Gated { ig: ig as i32, seq: x.dims()[1], idx: group_index(e)? };
            x.contiguous()?.apply_op3(&y.to_dtype(x.dtype())?.contiguous()?, &e.e, op)
        });
    }
    gated_residual(x, y, &e.slot(ig)?)
}

/// RMSNorm over the full width, split into heads, and RoPE when given:
/// `(B, L, D)` → `(B, L, H, Dh)`.
pub fn rms_norm_heads(x: &Tensor, w: &Tensor, eps: f64, heads: usize, rope: Option<&RopeTable>) -> Result<Tensor> {
    let (b, l, d) = x.dims3()?;
    #[cfg(feature = "cuda")]
    if crate::cuda::enabled_for(x) {
        return profile::scope("rms_norm_rope", x.device(), || {
            let op = crate::cuda::fused::RmsRope::new(eps, d / heads, l, rope.map(|r| (r.cos.clone(), r.sin.clone())));
            x.contiguous()?.apply_op2(&w.to_dtype(x.dtype())?, op)?.reshape((b, l, heads, d / heads))
        });
    }
    let n = rms_norm(x, w, eps)?.reshape((b, l, heads, d / heads))?; // (B, L, H, Dh)
    match rope {
        Some(r) => rope_interleaved(&n, &r.cos, &r.sin),
        None => Ok(n),
    }
}

/// Masked attention over `(B, L, H, Dh)` tensors, returning `(B, Lq, H, Dh)`:
/// the flash kernel on CUDA (bf16), the materialised composite elsewhere.
pub fn attention_blhd(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&AttnMask>) -> Result<Tensor> {
    #[cfg(feature = "cuda")]
    if crate::cuda::enabled_for(q) && q.dtype() == DType::BF16 && [16, 32, 64, 128].contains(&q.dim(3)?) {
        return profile::scope("attention", q.device(), || {
            let fm = match mask {
                Some(m) => {
                    let (qc, kc) = m.codes()?;
                    Some(crate::cuda::flash::FlashMask { q_tags: qc.clone(), k_tags: kc.clone(), window: m.window })
                }
                None => None,
            };
            crate::cuda::flash::flash_attention(q, k, &v.to_dtype(q.dtype())?, fm.as_ref())
        });
    }
    let add = mask.map(|m| m.additive()).transpose()?;
    let o = attention(&q.transpose(1, 2)?, &k.transpose(1, 2)?, &v.transpose(1, 2)?, add)?; // (B, H, Lq, Dh)
    o.transpose(1, 2) // (B, Lq, H, Dh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn t(v: &[f32], shape: &[usize]) -> Tensor {
        Tensor::from_vec(v.to_vec(), shape, &Device::Cpu).unwrap()
    }

    #[test]
    fn layer_norm_has_zero_mean_unit_var() {
        let x = t(&[1., 2., 3., 4., 10., 20., 30., 40.], &[2, 4]);
        let y = layer_norm(&x, 1e-6).unwrap().to_vec2::<f32>().unwrap();
        for row in y {
            let m: f32 = row.iter().sum::<f32>() / 4.0;
            let v: f32 = row.iter().map(|a| (a - m).powi(2)).sum::<f32>() / 4.0;
            assert!(m.abs() < 1e-5 && (v - 1.0).abs() < 1e-3, "{m} {v}");
        }
    }

    #[test]
    fn rope_rotates_pairs() {
        // One pair (1, 0) rotated by angle a is (cos a, sin a).
        let x = t(&[1.0, 0.0], &[1, 1, 1, 2]);
        let a = 0.3f32;
        let y = rope_interleaved(&x, &t(&[a.cos()], &[1, 1]), &t(&[a.sin()], &[1, 1])).unwrap();
        let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!((y[0] - a.cos()).abs() < 1e-6 && (y[1] - a.sin()).abs() < 1e-6, "{y:?}");
    }

    #[test]
    fn softmax_and_masked_attention_have_gradients() {
        let q = Var::from_tensor(&t(&[0.1, 0.2, 0.3, 0.4], &[1, 1, 2, 2])).unwrap();
        let mask = t(&[0.0, f32::NEG_INFINITY, 0.0, 0.0], &[2, 2]);
        let out = attention(q.as_tensor(), q.as_tensor(), q.as_tensor(), Some(&mask)).unwrap();
        // Row 0 may only see key 0, so it equals v[0].
        let o = out.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!((o[0] - 0.1).abs() < 1e-6 && (o[1] - 0.2).abs() < 1e-6, "{o:?}");
        let g = out.sqr().unwrap().sum_all().unwrap().backward().unwrap();
        let gq = g.get(q.as_tensor()).expect("gradient reaches q");
        let gv = gq.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(gv.iter().all(|x| x.is_finite()) && gv.iter().any(|x| *x != 0.0), "{gv:?}");
    }

    #[test]
    fn rms_norm_gradient_reaches_weight() {
        let x = t(&[1., 2., 3., 4.], &[1, 4]);
        let w = Var::from_tensor(&t(&[1., 1., 1., 1.], &[4])).unwrap();
        let y = rms_norm(&x, w.as_tensor(), 1e-6).unwrap();
        let g = (y * t(&[1., 2., 3., 4.], &[1, 4])).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(g.get(w.as_tensor()).is_some());
    }
}
