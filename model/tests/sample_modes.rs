//! The two inference modes: parallel mode advances two chunks per
//! main-model trajectory (counted forward passes); standard mode does not
//! touch the MCP modules, so an MCP-trained model stripped of them — or left
//! with them — generates exactly what the same model without MCP generates.

mod common;

use candle_core::{DType, Tensor};
use common::*;
use nf_model::sample::{generate, load_for_inference, strip_mcp, Conditioning, Mode, PassCounts, SampleConfig};
use nf_model::ModelConfig;

fn inputs(cfg: &ModelConfig, frames: usize) -> (Tensor, Conditioning) {
    let context = randn(&[1, cfg.latent_channels, 2, 4, 4], 1);
    let cond = Conditioning {
        text: cfg.has_text().then(|| randn(&[1, cfg.text_len, cfg.text_dim], 2)),
        actions: cfg.has_actions().then(|| randn(&[1, frames, cfg.actions_per_frame, cfg.action_dim], 3)),
    };
    (context, cond)
}

#[test]
fn parallel_mode_advances_two_chunks_per_main_trajectory() {
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 0);
    let (context, cond) = inputs(&cfg, 24);
    let steps = 3;
    for (mode, chunks, want) in [
        // context prefill + a commit after every trajectory but the last
        (
            Mode::Standard,
            4,
            PassCounts {
                main_denoise: 12,
                main_commit: 4,
                action_denoise: 0,
                mcp_denoise: 0,
                mcp_commit: 0,
                trajectories: 4,
                chunks: 4,
                replayed: 0, // the CPU replays no graph
            },
        ),
        (
            Mode::Parallel,
            4,
            PassCounts {
                main_denoise: 6,
                main_commit: 2,
                action_denoise: 0,
                mcp_denoise: 6,
                mcp_commit: 2,
                trajectories: 2,
                chunks: 4,
                replayed: 0, // the CPU replays no graph
            },
        ),
        // odd K: the last chunk is a main-only trajectory
        (
            Mode::Parallel,
            5,
            PassCounts {
                main_denoise: 9,
                main_commit: 3,
                action_denoise: 0,
                mcp_denoise: 6,
                mcp_commit: 3,
                trajectories: 3,
                chunks: 5,
                replayed: 0, // the CPU replays no graph
            },
        ),
    ] {
        let sc = SampleConfig { chunk_size: 2, steps, mode, ..SampleConfig::default() };
        let out = generate(&model, &sc, &context, &cond, chunks).unwrap();
        assert_eq!(out.counts, want, "{mode:?}, {chunks} chunks");
        assert_eq!(out.latents.dims(), &[1, cfg.latent_channels, 2 * chunks, 4, 4]);
        assert!(out.latents.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite()));
    }
    // Per main-model trajectory: parallel advances 2 chunks, standard 1.
    let par =
        generate(&model, &SampleConfig { steps, mode: Mode::Parallel, ..SampleConfig::default() }, &context, &cond, 4)
            .unwrap();
    assert_eq!(par.counts.chunks, 2 * par.counts.trajectories);
    assert_eq!(par.counts.main_denoise, steps * par.counts.trajectories);
}

#[test]
fn parallel_mode_first_chunk_is_the_standard_one() {
    // The main model's chunk of a parallel trajectory sees the same cache and
    // noise as in standard mode: the first generated chunk is identical.
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 0);
    let (context, cond) = inputs(&cfg, 24);
    let s = generate(&model, &SampleConfig { steps: 2, ..SampleConfig::default() }, &context, &cond, 2).unwrap();
    let p = generate(
        &model,
        &SampleConfig { steps: 2, mode: Mode::Parallel, ..SampleConfig::default() },
        &context,
        &cond,
        2,
    )
    .unwrap();
    let first = |t: &Tensor| t.narrow(2, 0, 2).unwrap();
    assert_eq!(max_diff(&first(&s.latents), &first(&p.latents)), 0.0);
    assert!(max_diff(&s.latents, &p.latents) > 0.0, "the second chunk comes from the MCP in parallel mode");
}

#[test]
fn standard_mode_costs_nothing_for_mcp() {
    // Name-keyed init: the main parameters of an MCP model and of the same
    // config with MCP off are equal, so their standard rollouts must be too.
    let with = ModelConfig::tiny();
    let mut without = with.clone();
    without.mcp.depths = 0;
    let m_with = model(&with, 7);
    let m_without = model(&without, 7);
    let stripped = strip_mcp(&m_with).unwrap();
    assert!(stripped.mcp.is_none());
    assert_eq!(stripped.params.num_elements(), m_with.main_param_count());
    assert_eq!(stripped.params.num_elements(), m_without.params.num_elements());
    assert_eq!(stripped.params.num_elements_with_prefix("mcp_"), 0);

    let (context, cond) = inputs(&with, 24);
    let sc = SampleConfig { steps: 3, ..SampleConfig::default() };
    let a = generate(&m_with, &sc, &context, &cond, 3).unwrap();
    let b = generate(&stripped, &sc, &context, &cond, 3).unwrap();
    let c = generate(&m_without, &sc, &context, &cond, 3).unwrap();
    assert_eq!(max_diff(&a.latents, &b.latents), 0.0);
    assert_eq!(max_diff(&b.latents, &c.latents), 0.0);
    assert_eq!((a.counts.mcp_denoise, a.counts.mcp_commit), (0, 0));

    // Loading for standard mode drops the MCP tensors, and shares (not copies) the rest.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    m_with.params.save_safetensors(&path).unwrap();
    let loaded = load_for_inference(&with, &path, Mode::Standard, DType::F32, &dev()).unwrap();
    assert_eq!(loaded.params.num_elements(), m_without.params.num_elements());
    let l = generate(&loaded, &sc, &context, &cond, 3).unwrap();
    assert_eq!(max_diff(&l.latents, &c.latents), 0.0);
    let full = load_for_inference(&with, &path, Mode::Parallel, DType::F32, &dev()).unwrap();
    assert_eq!(full.params.num_elements(), m_with.params.num_elements());
}

#[test]
fn video_only_model_without_text_generates() {
    let mut cfg = ModelConfig::tiny();
    cfg.action_dim = 0;
    cfg.text_dim = 0;
    let model = model(&cfg, 1);
    let (context, cond) = inputs(&cfg, 0);
    assert!(cond.text.is_none() && cond.actions.is_none());
    for mode in [Mode::Standard, Mode::Parallel] {
        let out =
            generate(&model, &SampleConfig { steps: 2, mode, ..SampleConfig::default() }, &context, &cond, 3).unwrap();
        assert_eq!(out.latents.dims(), &[1, cfg.latent_channels, 6, 4, 4]);
    }
}

#[test]
fn noise_is_keyed_by_sample_not_batch() {
    // Sample 1 of a batch of 2 generates what a batch of 1 with first_sample = 1 generates.
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 0);
    let ctx2 = randn(&[2, cfg.latent_channels, 2, 4, 4], 9);
    let text2 = randn(&[2, cfg.text_len, cfg.text_dim], 10);
    let act2 = randn(&[2, 8, cfg.actions_per_frame, cfg.action_dim], 11);
    let sc = SampleConfig { steps: 2, mode: Mode::Parallel, ..SampleConfig::default() };
    let both =
        generate(&model, &sc, &ctx2, &Conditioning { text: Some(text2.clone()), actions: Some(act2.clone()) }, 2)
            .unwrap();
    let one = generate(
        &model,
        &SampleConfig { first_sample: 1, ..sc.clone() },
        &ctx2.narrow(0, 1, 1).unwrap(),
        &Conditioning { text: Some(text2.narrow(0, 1, 1).unwrap()), actions: Some(act2.narrow(0, 1, 1).unwrap()) },
        2,
    )
    .unwrap();
    assert!(max_diff(&both.latents.narrow(0, 1, 1).unwrap(), &one.latents) < 1e-5);
}
