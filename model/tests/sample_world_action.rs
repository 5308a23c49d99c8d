//! World-action mode: with no actions given, the rollout generates them, a
//! chunk's actions decoded from its committed video (noisy action block
//! `2c+1` sees the clean video of chunk c: inverse dynamics, as trained).

mod common;

use candle_core::{DType, Tensor};
use common::*;
use nf_model::layers::{run_blocks, BlockInputs, BlocksText, Positions, RopeTable, StackRun, TokenMod};
use nf_model::mask::{AttnMask, SequenceLayout};
use nf_model::sample::{generate, Conditioning, Mode, Rollout, SampleConfig};
use nf_model::schedule::TIMESTEP_SCALE;
use nf_model::{ModelConfig, WanModel};

const B: usize = 2;
const H: usize = 4;
const W: usize = 4;

/// The action velocity of chunk c = frames/M − 1 recomputed in the training
/// layout over F = (c+1)·M frames: clean video of every frame, clean actions
/// of the frames before chunk c, noisy actions `a` in chunk c's slots;
/// everything the noisy actions cannot see holds zeros.
fn reference_action_velocity(
    model: &WanModel,
    m: usize,
    video: &Tensor,
    past_actions: &Tensor,
    text: &Tensor,
    a: &Tensor,
    sigma: f64,
) -> Tensor {
    let cfg = &model.cfg;
    let (b, c, f, h, w) = video.dims5().unwrap();
    let (gh, gw) = (h / 2, w / 2);
    let hw = gh * gw;
    let a_pf = cfg.actions_per_frame;
    let layout = SequenceLayout { frames: f, video_per_frame: hw, actions_per_frame: a_pf };
    let (nv, na) = (layout.video_tokens(), layout.action_tokens());
    let noisy_actions = Tensor::cat(&[&zeros(&[b, f - m, a_pf, cfg.action_dim]), a], 1).unwrap();
    let clean_actions = Tensor::cat(&[past_actions, &zeros(&[b, m, a_pf, cfg.action_dim])], 1).unwrap();
    let t0 = model.condition_embedder.time(&[0.0]).unwrap();
    let ace = model.condition_embedder_action.as_ref().unwrap();
    let ta0 = ace.time(&[0.0]).unwrap();
    let tan = ace.time(&[TIMESTEP_SCALE * sigma]).unwrap();
    let hidden = [
        model.embed_video(&zeros(&[b, c, f, h, w])).unwrap(),
        model.embed_video(video).unwrap(),
        model.embed_actions(&noisy_actions).unwrap(),
        model.embed_actions(&clean_actions).unwrap(),
    ];
    let mods = Tensor::cat(
        &[expand(&t0.proj, b, nv), expand(&t0.proj, b, nv), expand(&tan.proj, b, na), expand(&ta0.proj, b, na)],
        1,
    )
    .unwrap();
    let pv = Positions::video(f, gh, gw, 0.0);
    let pa = Positions::actions(f, a_pf, 0.0);
    let pos = Positions::concat(&[&pv, &pv, &pa, &pa]);
    let rope = RopeTable::new(&pos, cfg.head_dim(), cfg.rope_theta, &dev()).unwrap();
    let mask = AttnMask::training(&layout, m, 64, &dev());
    let text = model.project_text(Some(text)).unwrap().unwrap();
    let tm = TokenMod::uniform(mods, 1).unwrap();
    let inp = BlockInputs { text: BlocksText::Shared(&text), m: &tm, rope: &rope, mask: Some(&mask), consts: None };
    let x = Tensor::cat(&hidden, 1).unwrap();
    let hid = run_blocks(&model.blocks, &x, &inp, &StackRun::default()).unwrap().hidden;
    let n = m * a_pf;
    let at = 2 * nv + (f - m) * a_pf;
    let v = model.head.action(&hid.narrow(1, at, n).unwrap(), &per_token_time(&tan.temb, b, n)).unwrap();
    v.reshape((b, m, a_pf, cfg.action_dim)).unwrap()
}

#[test]
fn action_velocity_equals_the_training_layout() {
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 3);
    let m = 2;
    let text = randn(&[B, cfg.text_len, cfg.text_dim], 11);
    let cond = Conditioning { text: Some(text.clone()), actions: None };
    let sc = SampleConfig { chunk_size: m, ..SampleConfig::default() };
    let mut r = Rollout::new(&model, &sc, &cond, B, H, W).unwrap();
    assert!(r.generates_actions());
    let mut video = randn(&[B, cfg.latent_channels, m, H, W], 20);
    r.commit(&video).unwrap();
    let mut past = zeros(&[B, 0, cfg.actions_per_frame, cfg.action_dim]);
    for (step, sigma) in [0.9, 0.4, 0.1].into_iter().enumerate() {
        let a = randn(&[B, m, cfg.actions_per_frame, cfg.action_dim], 30 + step as u64);
        let v = r.action_velocity(&a, sigma).unwrap();
        let want = reference_action_velocity(&model, m, &video, &past, &text, &a, sigma);
        let d = max_diff(&v, &want);
        assert!(d < 1e-4, "chunk {step}: action velocity differs from the training layout by {d}");
        // commit these actions and the next chunk's video
        r.commit_actions(&a).unwrap();
        past = Tensor::cat(&[&past, &a], 1).unwrap();
        let next = randn(&[B, cfg.latent_channels, m, H, W], 40 + step as u64);
        r.commit(&next).unwrap();
        video = Tensor::cat(&[&video, &next], 2).unwrap();
    }
}

#[test]
fn generated_actions_have_the_configured_shape_in_both_modes() {
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 3);
    let context = randn(&[B, cfg.latent_channels, 4, H, W], 60); // 2 chunks
    let text = randn(&[B, cfg.text_len, cfg.text_dim], 11);
    for (mode, chunks, trajectories) in [(Mode::Standard, 3, 3), (Mode::Parallel, 3, 2), (Mode::Parallel, 4, 2)] {
        let sc = SampleConfig { chunk_size: 2, steps: 2, mode, cfg_scale: Some(2.0), ..SampleConfig::default() };
        let cond = Conditioning { text: Some(text.clone()), actions: None };
        let g = generate(&model, &sc, &context, &cond, chunks).unwrap();
        let a = g.actions.expect("world-action mode returns the actions");
        assert_eq!(a.dims(), &[B, (2 + chunks) * 2, cfg.actions_per_frame, cfg.action_dim], "{mode:?}");
        let v = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "{mode:?}");
        assert_eq!(g.counts.trajectories, trajectories, "{mode:?}");
        // one action trajectory per chunk of the context and of the rollout
        assert_eq!(g.counts.action_denoise, (2 + chunks) * sc.steps, "{mode:?}");
        assert_eq!(g.latents.dims(), &[B, cfg.latent_channels, chunks * 2, H, W]);
        // the same seed gives the same rollout
        let again = generate(&model, &sc, &context, &cond, chunks).unwrap();
        assert_eq!(max_diff(&again.actions.unwrap(), &a), 0.0);
    }
}

#[test]
fn given_actions_are_not_generated() {
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 3);
    let context = randn(&[1, cfg.latent_channels, 2, H, W], 60);
    let cond = Conditioning {
        text: Some(randn(&[1, cfg.text_len, cfg.text_dim], 11)),
        actions: Some(randn(&[1, 8, cfg.actions_per_frame, cfg.action_dim], 12)),
    };
    let sc = SampleConfig { chunk_size: 2, steps: 2, ..SampleConfig::default() };
    let g = generate(&model, &sc, &context, &cond, 2).unwrap();
    assert!(g.actions.is_none() && g.counts.action_denoise == 0);
    // and a video-only model has none to generate
    let mut vo = cfg.clone();
    vo.action_dim = 0;
    let model = nf_model::WanModel::init(&vo, 3, DType::F32, &dev()).unwrap();
    let cond = Conditioning { text: cond.text, actions: None };
    let g = generate(&model, &sc, &context, &cond, 2).unwrap();
    assert!(g.actions.is_none() && g.counts.action_denoise == 0);
}

#[test]
fn out_of_order_commits_are_refused() {
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 3);
    let cond = Conditioning { text: Some(randn(&[B, cfg.text_len, cfg.text_dim], 11)), actions: None };
    let sc = SampleConfig { chunk_size: 2, ..SampleConfig::default() };
    let mut r = Rollout::new(&model, &sc, &cond, B, H, W).unwrap();
    let a = randn(&[B, 2, cfg.actions_per_frame, cfg.action_dim], 1);
    let e = r.commit_actions(&a).unwrap_err().to_string();
    assert!(e.contains("actions of frames 0..2") && e.contains("up to frame 0"), "{e}");
    let v = randn(&[B, cfg.latent_channels, 2, H, W], 2);
    r.commit(&v).unwrap();
    let e = r.commit(&v).unwrap_err().to_string();
    assert!(e.contains("before the actions of frames 0..2"), "{e}");
    let e = r.velocity(&v, None, 0.5).unwrap_err().to_string();
    assert!(e.contains("before the actions of frames 0..2"), "{e}");
    let e = r.action_velocity(&randn(&[B, 2, cfg.actions_per_frame, 3], 3), 0.5).unwrap_err().to_string();
    assert!(e.contains("noisy actions") && e.contains("[2, 2, 2, 4]"), "{e}");
}
