//! Fixture builders shared by the model's integration tests.
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor};
use nf_model::{Batch, BatchDims, ModelConfig, Objective, ObjectiveConfig, Rng, StepDraws, WanModel};

pub fn dev() -> Device {
    Device::Cpu
}

/// A random batch of `b` samples of `f` frames of `h × w` latents for `cfg`.
pub fn batch(cfg: &ModelConfig, b: usize, f: usize, h: usize, w: usize, seed: u64) -> Batch {
    let mut rng = Rng::new(seed);
    let c = cfg.latent_channels;
    let latents = Tensor::from_vec(rng.normals_f32(b * c * f * h * w), (b, c, f, h, w), &dev()).unwrap();
    let text = cfg.has_text().then(|| {
        Tensor::from_vec(rng.normals_f32(b * cfg.text_len * cfg.text_dim), (b, cfg.text_len, cfg.text_dim), &dev())
            .unwrap()
    });
    let actions = cfg.has_actions().then(|| {
        let n = b * f * cfg.actions_per_frame * cfg.action_dim;
        Tensor::from_vec(rng.normals_f32(n), (b, f, cfg.actions_per_frame, cfg.action_dim), &dev()).unwrap()
    });
    Batch { latents, text, actions }
}

pub fn model(cfg: &ModelConfig, seed: u64) -> WanModel {
    WanModel::init(cfg, seed, DType::F32, &dev()).unwrap()
}

/// Draws for step `step` with the chunk size forced to `m` and history on/off.
pub fn draws(model: &WanModel, obj: &Objective, dims: &BatchDims, step: u64, m: usize, history: bool) -> StepDraws {
    // find a step whose history coin matches, then force M
    let mut s = step;
    loop {
        let mut d = obj.sample_draws(model, dims, 7, s, 0).unwrap();
        if d.history.is_some() == history {
            d.chunk_size = m;
            return d;
        }
        s += 1000;
    }
}

pub fn objective(cfg: &ModelConfig) -> Objective {
    let mut o = ObjectiveConfig::default();
    o.mcp_loss_weights.truncate(cfg.mcp.depths);
    Objective::new(&o)
}

pub fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap()
}

pub fn randn(shape: &[usize], seed: u64) -> Tensor {
    let n = shape.iter().product();
    Tensor::from_vec(Rng::new(seed).normals_f32(n), shape, &dev()).unwrap()
}

pub fn zeros(shape: &[usize]) -> Tensor {
    Tensor::zeros(shape, DType::F32, &dev()).unwrap()
}

pub fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
}

/// `(1, …)` conditioning over `(b, n, …)` tokens.
/// The head's time embedding `temb (1, D)` for each of `n` tokens, one
/// group per token (as these references' block modulation).
pub fn per_token_time(temb: &Tensor, b: usize, n: usize) -> nf_model::layers::HeadTime {
    let groups = nf_model::layers::GroupMap::new(vec![1; n], temb.device());
    nf_model::layers::HeadTime { temb: expand(temb, b, n), groups }
}

pub fn expand(t: &Tensor, b: usize, n: usize) -> Tensor {
    let mut shape = vec![b, n];
    shape.extend(&t.dims()[1..]);
    t.unsqueeze(1).unwrap().broadcast_as(shape).unwrap().contiguous().unwrap()
}
