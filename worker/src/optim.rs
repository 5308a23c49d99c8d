//! AdamW with fp32 master weights and fp32 moments over a flat buffer (the
//! full parameter space, or this rank's shard of it), its learning-rate
//! schedule, and gradient clipping.
//!
//! Update (PyTorch `AdamW`, decoupled weight decay), per element:
//! ```text
//! p ← p − lr·wd·p
//! m ← β1·m + (1−β1)·g          v ← β2·v + (1−β2)·g²
//! p ← p − lr · (m / (1−β1^t)) / (sqrt(v / (1−β2^t)) + eps)
//! ```
//! Weight decay applies to every parameter, as LingBot-VA / Next Forcing's
//! `train.py` does.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

/// `[optimizer]` of the run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimizerConfig {
    /// Peak learning rate (after warmup).
    pub lr: f64,
    /// Steps of linear warmup from lr/warmup_steps to lr; 0 = none.
    pub warmup_steps: u64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Clip the global gradient L2 norm to this value; 0 = no clipping.
    pub grad_clip: f64,
}

impl Default for OptimizerConfig {
    /// LingBot-VA / Next Forcing: AdamW(0.9, 0.95, eps 1e-8, wd 0.1), clip 2.0;
    /// NF's lr 2e-5 with warmup 100 is for a pretrained 5B model, the tiny
    /// default trains from scratch and uses a larger lr.
    fn default() -> Self {
        Self { lr: 2e-4, warmup_steps: 20, beta1: 0.9, beta2: 0.95, eps: 1e-8, weight_decay: 0.1, grad_clip: 2.0 }
    }
}

impl OptimizerConfig {
    /// Learning rate of (0-based) step `step`: `lr · min(1, (step+1)/warmup)`.
    pub fn lr_at(&self, step: u64) -> f64 {
        if self.warmup_steps == 0 {
            self.lr
        } else {
            self.lr * ((step + 1) as f64 / self.warmup_steps as f64).min(1.0)
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        let ok = |x: f64| x.is_finite() && x >= 0.0;
        if !(ok(self.lr) && ok(self.eps) && ok(self.weight_decay) && ok(self.grad_clip)) {
            return Err(format!("optimizer values must be finite and non-negative: {self:?}"));
        }
        if !(0.0..1.0).contains(&self.beta1) || !(0.0..1.0).contains(&self.beta2) {
            return Err(format!("betas ({}, {}) must be in [0, 1)", self.beta1, self.beta2));
        }
        Ok(())
    }
}

/// Scale that clips a gradient of norm `norm` to `max_norm` (1 if no clip).
pub fn clip_scale(norm: f64, max_norm: f64) -> f64 {
    if max_norm > 0.0 && norm > max_norm {
        max_norm / (norm + 1e-6)
    } else {
        1.0
    }
}

/// AdamW state over a flat f32 buffer. On CPU and CUDA the three vectors are
/// views of one `[master | exp_avg | exp_avg_sq]` buffer updated in place in
/// one pass (CPU: [`FusedAdamW`], threads over slices; CUDA:
/// `nf_model::cuda::fused::AdamWStep`); elsewhere with tensor ops.
#[derive(Debug)]
pub struct AdamW {
    pub cfg: OptimizerConfig,
    /// Optimizer steps taken (bias-correction exponent t).
    pub t: u64,
    pub master: Tensor,
    pub m: Tensor,
    pub v: Tensor,
    /// The packed state on CUDA (`master`, `m`, `v` are its narrow views).
    packed: Option<Tensor>,
}

/// One AdamW update of the packed `(3n,)` state by a gradient `(n,)`, in
/// place, on CPU: the formula of the CUDA kernel `nf_adamw_f32`, element by
/// element in f32, over `RAYON_NUM_THREADS` slices (elements are
/// independent, so the result does not depend on the thread count). The
/// tensor-op version made ~10 single-threaded passes with a fresh 1.5 GB
/// buffer each for the small preset: 26.6 s of a 66 s CPU step.
#[derive(Clone, Copy, Debug)]
struct FusedAdamW {
    lr: f32,
    b1: f32,
    b2: f32,
    eps: f32,
    wd: f32,
    bc1: f32,
    bc2: f32,
    gscale: f32,
}

impl FusedAdamW {
    fn update(&self, p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32]) {
        for (((p, m), v), &g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
            let g = g * self.gscale;
            let mi = self.b1 * *m + (1.0 - self.b1) * g;
            let vi = self.b2 * *v + (1.0 - self.b2) * g * g;
            *m = mi;
            *v = vi;
            let upd = (mi / self.bc1) / ((vi / self.bc2).sqrt() + self.eps);
            *p = *p * (1.0 - self.lr * self.wd) - self.lr * upd;
        }
    }
}

impl candle_core::InplaceOp2 for FusedAdamW {
    fn name(&self) -> &'static str {
        "nf-adamw-cpu"
    }

    fn cpu_fwd(&self, s: &mut candle_core::CpuStorage, sl: &candle_core::Layout, g: &candle_core::CpuStorage, gl: &candle_core::Layout) -> candle_core::Result<()> {
        use candle_core::CpuStorage;
        let n = gl.shape().elem_count();
        let (CpuStorage::F32(st), CpuStorage::F32(gs)) = (s, g) else {
            candle_core::bail!("fused AdamW wants f32 state and gradient");
        };
        if sl.shape().elem_count() != 3 * n || !sl.is_contiguous() || !gl.is_contiguous() {
            candle_core::bail!("fused AdamW wants contiguous state (3n = {}) and gradient (n = {n})", sl.shape().elem_count());
        }
        let st = &mut st[sl.start_offset()..sl.start_offset() + 3 * n];
        let gs = &gs[gl.start_offset()..gl.start_offset() + n];
        let (p, rest) = st.split_at_mut(n);
        let (m, v) = rest.split_at_mut(n);
        let chunk = n.div_ceil(candle_core::utils::get_num_threads().max(1)).max(1 << 16);
        std::thread::scope(|scope| {
            for (((p, m), v), g) in p.chunks_mut(chunk).zip(m.chunks_mut(chunk)).zip(v.chunks_mut(chunk)).zip(gs.chunks(chunk)) {
                scope.spawn(move || self.update(p, m, v, g));
            }
        });
        Ok(())
    }
}

impl AdamW {
    /// Fresh state over `master` (fp32 master weights, flat).
    pub fn new(cfg: &OptimizerConfig, master: Tensor) -> candle_core::Result<Self> {
        let master = master.to_dtype(DType::F32)?;
        let m = master.zeros_like()?;
        let v = master.zeros_like()?;
        Self::restore(cfg, master, m, v, 0)
    }

    /// State from saved vectors (all `(n,)` f32 on one device).
    pub fn restore(cfg: &OptimizerConfig, master: Tensor, m: Tensor, v: Tensor, t: u64) -> candle_core::Result<Self> {
        let (master, m, v) = (master.to_dtype(DType::F32)?, m.to_dtype(DType::F32)?, v.to_dtype(DType::F32)?);
        #[cfg(feature = "cuda")]
        let fused = master.device().is_cpu() || nf_model::cuda::enabled_for(&master);
        #[cfg(not(feature = "cuda"))]
        let fused = master.device().is_cpu();
        if fused {
            let n = master.elem_count();
            let packed = Tensor::cat(&[master.flatten_all()?, m.flatten_all()?, v.flatten_all()?], 0)?; // (3n,)
            return Ok(Self {
                cfg: cfg.clone(),
                t,
                master: packed.narrow(0, 0, n)?,
                m: packed.narrow(0, n, n)?,
                v: packed.narrow(0, 2 * n, n)?,
                packed: Some(packed),
            });
        }
        Ok(Self { cfg: cfg.clone(), t, master, m, v, packed: None })
    }

    /// The same state updated with tensor ops instead of the fused step (the
    /// reference the fused CPU step is tested against).
    #[cfg(test)]
    fn unfused(mut self) -> candle_core::Result<Self> {
        if self.packed.take().is_some() {
            (self.master, self.m, self.v) = (self.master.copy()?, self.m.copy()?, self.v.copy()?);
        }
        Ok(self)
    }

    /// One update with gradient `g` (same length as the master), already
    /// averaged over ranks, scaled by `grad_scale` (clipping), at rate `lr`.
    pub fn step(&mut self, g: &Tensor, grad_scale: f64, lr: f64) -> candle_core::Result<()> {
        let c = &self.cfg;
        self.t += 1;
        if let Some(p) = &self.packed {
            let op = FusedAdamW {
                lr: lr as f32,
                b1: c.beta1 as f32,
                b2: c.beta2 as f32,
                eps: c.eps as f32,
                wd: c.weight_decay as f32,
                bc1: (1.0 - c.beta1.powi(self.t as i32)) as f32,
                bc2: (1.0 - c.beta2.powi(self.t as i32)) as f32,
                gscale: grad_scale as f32,
            };
            let g = g.to_dtype(DType::F32)?.contiguous()?;
            #[cfg(feature = "cuda")]
            if !p.device().is_cpu() {
                let op = nf_model::cuda::fused::AdamWStep {
                    lr: op.lr,
                    b1: op.b1,
                    b2: op.b2,
                    eps: op.eps,
                    wd: op.wd,
                    bc1: op.bc1,
                    bc2: op.bc2,
                    gscale: op.gscale,
                };
                return p.inplace_op2(&g, &op);
            }
            return p.inplace_op2(&g, &op);
        }
        let g = if grad_scale != 1.0 { (g * grad_scale)? } else { g.clone() };
        self.m = ((&self.m * c.beta1)? + (&g * (1.0 - c.beta1))?)?;
        self.v = ((&self.v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
        let bc1 = 1.0 - c.beta1.powi(self.t as i32);
        let bc2 = 1.0 - c.beta2.powi(self.t as i32);
        let denom = ((&self.v / bc2)?.sqrt()? + c.eps)?;
        let update = ((&self.m / bc1)? / denom)?;
        let decayed = (&self.master * (1.0 - lr * c.weight_decay))?;
        self.master = (decayed - (update * lr)?)?;
        Ok(())
    }

    /// The state as named tensors (for a safetensors shard file).
    pub fn state_tensors(&self) -> candle_core::Result<HashMap<String, Tensor>> {
        let cpu = Device::Cpu;
        let mut m = HashMap::new();
        m.insert("master".to_string(), self.master.to_device(&cpu)?);
        m.insert("exp_avg".to_string(), self.m.to_device(&cpu)?);
        m.insert("exp_avg_sq".to_string(), self.v.to_device(&cpu)?);
        m.insert("step".to_string(), Tensor::new(&[self.t as i64], &cpu)?);
        Ok(m)
    }

    /// Restores from [`Self::state_tensors`] output, onto `device`.
    pub fn from_state(cfg: &OptimizerConfig, t: &HashMap<String, Tensor>, device: &Device) -> Result<Self, String> {
        let get = |k: &str| t.get(k).ok_or_else(|| format!("optimizer state has no `{k}` tensor"));
        let f = |k: &str| -> Result<Tensor, String> {
            get(k)?.to_dtype(DType::F32).and_then(|x| x.to_device(device)).map_err(|e| e.to_string())
        };
        let (master, m, v) = (f("master")?, f("exp_avg")?, f("exp_avg_sq")?);
        if m.dims() != master.dims() || v.dims() != master.dims() {
            return Err(format!(
                "optimizer state shapes disagree: master {:?}, exp_avg {:?}, exp_avg_sq {:?}",
                master.dims(),
                m.dims(),
                v.dims()
            ));
        }
        let step = get("step")?.flatten_all().and_then(|s| s.to_vec1::<i64>()).map_err(|e| e.to_string())?;
        let t = *step.first().ok_or("optimizer `step` is empty")? as u64;
        Self::restore(cfg, master, m, v, t).map_err(|e| e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_a_hand_computed_adamw_step() {
        let cfg = OptimizerConfig { lr: 0.1, warmup_steps: 0, weight_decay: 0.1, grad_clip: 0.0, ..Default::default() };
        let mut o = AdamW::new(&cfg, Tensor::new(&[1.0f32, -2.0], &Device::Cpu).unwrap()).unwrap();
        let g = Tensor::new(&[0.5f32, -0.25], &Device::Cpu).unwrap();
        o.step(&g, 1.0, 0.1).unwrap();
        // t=1: m̂ = g, v̂ = g², update = g/(|g|+eps) = sign(g)
        let p = o.master.to_vec1::<f32>().unwrap();
        let expect = [1.0 * (1.0 - 0.01) - 0.1, -2.0 * (1.0 - 0.01) + 0.1];
        for (a, b) in p.iter().zip(expect) {
            assert!((*a as f64 - b).abs() < 1e-6, "{p:?}");
        }
        let st = o.state_tensors().unwrap();
        let back = AdamW::from_state(&cfg, &st, &Device::Cpu).unwrap();
        assert_eq!(back.t, 1);
        assert_eq!(back.m.to_vec1::<f32>().unwrap(), o.m.to_vec1::<f32>().unwrap());
    }

    #[test]
    fn fused_cpu_step_matches_the_tensor_op_step() {
        let cfg = OptimizerConfig { lr: 1e-2, weight_decay: 0.05, ..Default::default() };
        let n = (1 << 16) * 3 + 11; // several slices and a ragged tail
        let r = |seed: u64| Tensor::from_vec(nf_model::Rng::new(seed).normals_f32(n), n, &Device::Cpu).unwrap();
        let mut fused = AdamW::new(&cfg, r(1)).unwrap();
        assert!(fused.packed.is_some(), "CPU state is packed for the fused step");
        let mut plain = AdamW::new(&cfg, r(1)).unwrap().unfused().unwrap();
        for step in 0..5u64 {
            let g = r(10 + step);
            fused.step(&g, 0.7, 1e-2).unwrap();
            plain.step(&g, 0.7, 1e-2).unwrap();
        }
        for (name, a, b) in [("master", &fused.master, &plain.master), ("exp_avg", &fused.m, &plain.m), ("exp_avg_sq", &fused.v, &plain.v)] {
            let d = (a - b).unwrap().abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            let s = b.abs().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap();
            assert!(d <= 1e-6 * s.max(1.0), "{name}: max |fused - tensor ops| = {d} (scale {s})");
        }
    }

    #[test]
    fn warmup_then_constant() {
        let c = OptimizerConfig { lr: 1.0, warmup_steps: 4, ..Default::default() };
        let lrs: Vec<f64> = (0..6).map(|s| c.lr_at(s)).collect();
        assert_eq!(lrs, vec![0.25, 0.5, 0.75, 1.0, 1.0, 1.0]);
        assert_eq!(clip_scale(1.0, 2.0), 1.0);
        assert!((clip_scale(4.0, 2.0) - 0.5).abs() < 1e-6);
    }
}
