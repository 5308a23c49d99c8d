//! Weights round-trip through safetensors by name; explicit-batch files
//! reproduce the losses; the chunk size covers 1..=4 uniformly.

mod common;

use candle_core::{DType, Device};
use common::*;
use nf_model::{explicit, ModelConfig, ModelError, WanModel};

#[test]
fn weights_save_and_load_by_name_and_reproduce_the_loss() {
    let cfg = ModelConfig::tiny();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    let m = model(&cfg, 3);
    m.params.save_safetensors(&path).unwrap();
    let loaded = WanModel::load(&cfg, &path, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(loaded.params.names(), m.params.names());
    let obj = objective(&cfg);
    let b = batch(&cfg, 1, 5, 4, 4, 1);
    let d = obj.sample_draws(&m, &b.dims(&cfg).unwrap(), 1, 1, 0).unwrap();
    let l1 = obj.forward_train(&m, &b, &d).unwrap().values().unwrap();
    let l2 = obj.forward_train(&loaded, &b, &d).unwrap().values().unwrap();
    assert_eq!(l1, l2);
    // documented names
    for name in [
        "patch_embedding_mlp.weight",
        "condition_embedder.time_embedder.linear_1.weight",
        "condition_embedder.time_proj.weight",
        "condition_embedder.text_embedder.linear_2.bias",
        "condition_embedder_action.time_embedder.linear_2.weight",
        "action_embedder.weight",
        "blocks.0.attn1.to_q.weight",
        "blocks.0.attn1.to_out.0.weight",
        "blocks.0.attn1.norm_q.weight",
        "blocks.0.attn2.to_k.weight",
        "blocks.0.norm2.weight",
        "blocks.0.ffn.net.0.proj.weight",
        "blocks.0.ffn.net.2.weight",
        "blocks.3.scale_shift_table",
        "scale_shift_table",
        "proj_out.weight",
        "action_proj_out.weight",
        "mcp_hidden_fuser.0.weight",
        "mcp_hidden_fuser.2.weight",
        "mcp_input_projections.2.weight",
        "mcp_blocks.2.0.ffn.net.2.bias",
    ] {
        assert!(m.params.get(name).is_some(), "missing documented tensor {name}");
    }
}

#[test]
fn loading_weights_of_another_config_names_the_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    model(&ModelConfig::tiny(), 0).params.save_safetensors(&path).unwrap();
    let mut wider = ModelConfig::tiny();
    wider.ffn_dim = 256;
    let e = WanModel::load(&wider, &path, DType::F32, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("ffn.net.0.proj") && e.contains("[256, 64]") && e.contains("[128, 64]"), "{e}");
    let mut no_mcp = ModelConfig::tiny();
    no_mcp.mcp.depths = 0;
    match WanModel::load(&no_mcp, &path, DType::F32, &Device::Cpu) {
        Err(ModelError::UnexpectedTensors(t)) => assert!(t.iter().any(|n| n.starts_with("mcp_"))),
        other => panic!("expected UnexpectedTensors, got {:?}", other.map(|_| ())),
    }
}

#[test]
fn explicit_batch_files_reproduce_the_losses() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 1);
    let obj = objective(&cfg);
    let b = batch(&cfg, 2, 5, 4, 4, 2);
    let dims = b.dims(&cfg).unwrap();
    for history in [false, true] {
        let d = draws(&m, &obj, &dims, 2, 1, history);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("batch.safetensors");
        explicit::save(&p, &b, &d).unwrap();
        let (b2, d2) = explicit::load(&p, &cfg, &Device::Cpu).unwrap();
        assert_eq!(d2.history.is_some(), history);
        let l1 = obj.forward_train(&m, &b, &d).unwrap().values().unwrap();
        let l2 = obj.forward_train(&m, &b2, &d2).unwrap().values().unwrap();
        assert_eq!(l1, l2);
    }
}

#[test]
fn explicit_batch_missing_tensor_is_named() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 1);
    let obj = objective(&cfg);
    let b = batch(&cfg, 1, 5, 4, 4, 2);
    let d = obj.sample_draws(&m, &b.dims(&cfg).unwrap(), 0, 0, 0).unwrap();
    let mut t = d.to_tensors(1, 5).unwrap();
    t.remove("mcp.2.noise");
    t.insert("latents".into(), b.latents.clone());
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("b.safetensors");
    candle_core::safetensors::save(&t, &p).unwrap();
    let e = explicit::load(&p, &cfg, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("mcp.2.noise"), "{e}");
}

#[test]
fn chunk_size_covers_one_to_four_uniformly_and_is_shared_by_ranks() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 0);
    let obj = objective(&cfg);
    let b = batch(&cfg, 1, 4, 2, 2, 0);
    let dims = b.dims(&cfg).unwrap();
    let mut counts = [0usize; 5];
    let steps = 2000;
    for step in 0..steps {
        let d0 = obj.sample_draws(&m, &dims, 42, step, 0).unwrap();
        let d1 = obj.sample_draws(&m, &dims, 42, step, 7).unwrap();
        assert_eq!(d0.chunk_size, d1.chunk_size, "every rank draws the same M");
        assert_eq!(d0.window, d1.window);
        assert_eq!(d0.history.is_some(), d1.history.is_some());
        assert!((4..=64).contains(&d0.window));
        counts[d0.chunk_size] += 1;
    }
    assert_eq!(counts[0], 0);
    for (m, &c) in counts.iter().enumerate().skip(1) {
        // expected 500 each; 4.5 sigma ≈ 87
        assert!((c as i64 - 500).abs() < 90, "M = {m} drawn {c} times of {steps}: {counts:?}");
    }
}
