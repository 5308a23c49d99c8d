//! Bad input gets an error naming the tensor, the expected and the actual
//! shape — never a panic.

mod common;

use candle_core::{Device, Tensor};
use common::*;
use nf_model::{Batch, ModelConfig};

fn err_of(cfg: &ModelConfig, b: &Batch, m: usize) -> String {
    let model = model(cfg, 0);
    let obj = objective(cfg);
    let good = batch(cfg, 2, 5, 4, 4, 0);
    let mut d = obj.sample_draws(&model, &good.dims(cfg).unwrap(), 0, 0, 0).unwrap();
    d.chunk_size = m;
    obj.forward_train(&model, b, &d).unwrap_err().to_string()
}

fn zeros(shape: &[usize]) -> Tensor {
    Tensor::zeros(shape, candle_core::DType::F32, &Device::Cpu).unwrap()
}

#[test]
fn wrong_latent_rank() {
    let cfg = ModelConfig::tiny();
    let mut b = batch(&cfg, 2, 5, 4, 4, 0);
    b.latents = zeros(&[2, 4, 5, 16]);
    let e = err_of(&cfg, &b, 1);
    assert!(e.contains("batch.latents") && e.contains("rank 5") && e.contains("[2, 4, 5, 16]"), "{e}");
}

#[test]
fn wrong_channel_count() {
    let cfg = ModelConfig::tiny();
    let mut b = batch(&cfg, 2, 5, 4, 4, 0);
    b.latents = zeros(&[2, 3, 5, 4, 4]);
    let e = err_of(&cfg, &b, 1);
    assert!(e.contains("batch.latents") && e.contains("C=4") && e.contains("3 channels"), "{e}");
}

#[test]
fn spatial_size_not_divisible_by_patch() {
    let cfg = ModelConfig::tiny();
    let mut b = batch(&cfg, 2, 5, 4, 4, 0);
    b.latents = zeros(&[2, 4, 5, 5, 4]);
    let e = err_of(&cfg, &b, 1);
    assert!(e.contains("batch.latents") && e.contains("divisible by 2"), "{e}");
}

#[test]
fn fewer_frames_than_one_chunk() {
    let cfg = ModelConfig::tiny();
    let b = batch(&cfg, 2, 2, 4, 4, 0);
    let model = model(&cfg, 0);
    let obj = objective(&cfg);
    let mut d = obj.sample_draws(&model, &b.dims(&cfg).unwrap(), 0, 0, 0).unwrap();
    d.chunk_size = 3;
    let e = obj.forward_train(&model, &b, &d).unwrap_err().to_string();
    assert!(e.contains("2 latent frames") && e.contains("M = 3"), "{e}");
}

#[test]
fn noise_that_does_not_match_the_batch() {
    let cfg = ModelConfig::tiny();
    let b = batch(&cfg, 2, 6, 4, 4, 0); // draws were made for 5 frames
    let e = err_of(&cfg, &b, 1);
    assert!(e.contains("draws.video.noise") && e.contains("[2, 4, 5, 4, 4]") && e.contains("[2, 4, 6, 4, 4]"), "{e}");
}

#[test]
fn text_dims_that_do_not_match_the_config() {
    let cfg = ModelConfig::tiny();
    let mut b = batch(&cfg, 2, 5, 4, 4, 0);
    b.text = Some(zeros(&[2, 4, 12]));
    let e = err_of(&cfg, &b, 1);
    assert!(e.contains("batch.text") && e.contains("[2, 4, 16]") && e.contains("[2, 4, 12]"), "{e}");
    b.text = None;
    let e = err_of(&cfg, &b, 1);
    assert!(e.contains("batch.text is missing"), "{e}");
}

#[test]
fn action_dims_that_do_not_match_the_config() {
    let cfg = ModelConfig::tiny();
    let mut b = batch(&cfg, 2, 5, 4, 4, 0);
    b.actions = Some(zeros(&[2, 5, 2, 7]));
    let e = err_of(&cfg, &b, 1);
    assert!(e.contains("batch.actions") && e.contains("[2, 5, 2, 4]") && e.contains("[2, 5, 2, 7]"), "{e}");
}

#[test]
fn chunk_size_outside_one_to_four() {
    let cfg = ModelConfig::tiny();
    let b = batch(&cfg, 2, 5, 4, 4, 0);
    for m in [0, 5] {
        let e = err_of(&cfg, &b, m);
        assert!(e.contains(&format!("M = {m}")) && e.contains("1..=4"), "{e}");
    }
}

#[test]
fn a_video_only_model_refuses_actions_and_runs_without_them() {
    let mut cfg = ModelConfig::tiny();
    cfg.action_dim = 0;
    cfg.text_dim = 0;
    let model = model(&cfg, 0);
    let obj = objective(&cfg);
    let b = batch(&cfg, 2, 5, 4, 4, 0);
    assert!(b.actions.is_none() && b.text.is_none());
    let d = obj.sample_draws(&model, &b.dims(&cfg).unwrap(), 0, 0, 0).unwrap();
    let l = obj.forward_train(&model, &b, &d).unwrap().values().unwrap();
    assert!(l.action.is_none() && l.total.is_finite());
    assert!(!model.params.names().iter().any(|n| n.contains("action") || n.contains("attn2")));
    let with_actions = Batch { actions: Some(zeros(&[2, 5, 2, 4])), ..b };
    let e = obj.forward_train(&model, &with_actions, &d).unwrap_err().to_string();
    assert!(e.contains("video-only"), "{e}");
}
