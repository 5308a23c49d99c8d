//! KV-cache equivalence: cached inference equals recomputing the whole
//! sequence without a cache, in the training layout
//! `[noisy video | clean video | noisy action | clean action]` under the
//! training mask (`BlockMask::training`) and, for the MCP, exactly the
//! objective's depth-1 sequence `[z | fused clean video | action states]` —
//! for both modes, with and without CFG and attention window, per velocity
//! and for whole generated rollouts.

mod common;

use candle_core::Tensor;
use common::*;
use nf_model::layers::{run_blocks, unpatchify, BlockInputs, BlocksText, Positions, RopeTable, StackRun, TokenMod};
use nf_model::mask::{AttnMask, SequenceLayout};
use nf_model::rng::Rng;
use nf_model::sample::{generate, Conditioning, Mode, Rollout, SampleConfig, SAMPLE_NOISE};
use nf_model::schedule::{euler_sigmas, TIMESTEP_SCALE};
use nf_model::{ModelConfig, WanModel};

const TOL: f32 = 1e-4;
const B: usize = 2;
const H: usize = 4;
const W: usize = 4;

/// One branch of the full recomputation: noisy chunk i = clean frames / M,
/// sequence of F = (i+1)·M frames in the training layout. Frames the noisy
/// chunk cannot see (other noisy frames, the clean copy of chunk i) hold zeros.
#[allow(clippy::too_many_arguments)]
fn reference_branch(
    model: &WanModel,
    m: usize,
    window: usize,
    clean: &Tensor,
    actions: Option<&Tensor>,
    text: Option<&Tensor>,
    x: &Tensor,
    x_next: Option<&Tensor>,
    sigma: f64,
) -> (Tensor, Option<Tensor>) {
    let cfg = &model.cfg;
    let (b, c, fc, h, w) = clean.dims5().unwrap();
    let i = fc / m;
    let f = fc + m;
    let (gh, gw) = (h / 2, w / 2);
    let hw = gh * gw;
    let a_pf = if cfg.has_actions() { cfg.actions_per_frame } else { 0 };
    let layout = SequenceLayout { frames: f, video_per_frame: hw, actions_per_frame: a_pf };
    let (nv, na) = (layout.video_tokens(), layout.action_tokens());
    let pad = zeros(&[b, c, fc, h, w]);
    let noisy = Tensor::cat(&[&pad, x], 2).unwrap();
    let clean_full = Tensor::cat(&[clean, &zeros(&[b, c, m, h, w])], 2).unwrap();
    let ce = &model.condition_embedder;
    let tn = ce.time(&[TIMESTEP_SCALE * sigma]).unwrap();
    let t0 = ce.time(&[0.0]).unwrap();
    let mut hidden = vec![model.embed_video(&noisy).unwrap(), model.embed_video(&clean_full).unwrap()];
    let mut mods = vec![expand(&tn.proj, b, nv), expand(&t0.proj, b, nv)];
    let pv = Positions::video(f, gh, gw, 0.0);
    let mut pos = vec![pv.clone(), pv];
    if let (Some(a), Some(ace)) = (actions, &model.condition_embedder_action) {
        let a = a.narrow(1, 0, f).unwrap();
        let ta = ace.time(&[0.0]).unwrap();
        hidden.push(model.embed_actions(&a.zeros_like().unwrap()).unwrap());
        hidden.push(model.embed_actions(&a).unwrap());
        mods.push(expand(&ta.proj, b, na));
        mods.push(expand(&ta.proj, b, na));
        let pa = Positions::actions(f, a_pf, 0.0);
        pos.push(pa.clone());
        pos.push(pa);
    }
    let xs = Tensor::cat(&hidden, 1).unwrap();
    let mods = Tensor::cat(&mods, 1).unwrap();
    let pos = Positions::concat(&pos.iter().collect::<Vec<_>>());
    let rope = RopeTable::new(&pos, cfg.head_dim(), cfg.rope_theta, &dev()).unwrap();
    let mask = AttnMask::training(&layout, m, window, &dev());
    let text = model.project_text(text).unwrap();
    let text = text.as_ref().map_or(BlocksText::None, BlocksText::Shared);
    let collect: Vec<usize> = model.mcp.as_ref().map(|c| c.fusion_layers.clone()).unwrap_or_default();
    // per-token modulation: one group per token
    let tm = TokenMod::uniform(mods.clone(), 1).unwrap();
    let inp = BlockInputs { text, m: &tm, rope: &rope, mask: Some(&mask), consts: None };
    let main = run_blocks(&model.blocks, &xs, &inp, &StackRun { collect: &collect, ..Default::default() }).unwrap();
    let (hid, collected) = (main.hidden, main.collected);
    let at = i * m * hw;
    let n = m * hw;
    let v = model.head.video(&hid.narrow(1, at, n).unwrap(), &per_token_time(&tn.temb, b, n)).unwrap();
    let v = unpatchify(&v, c, m, h, w, 2, 2).unwrap();

    let v_next = x_next.map(|xn| {
        let chain = model.mcp.as_ref().unwrap();
        let fused = chain
            .fuser
            .forward(&collected.iter().map(|t| t.narrow(1, 0, 2 * nv).unwrap()).collect::<Vec<_>>())
            .unwrap();
        let h_prev = fused.narrow(1, 0, nv).unwrap();
        let mut ctx = vec![fused.narrow(1, nv, nv).unwrap()];
        if na > 0 {
            ctx.push(hid.narrow(1, 2 * nv, 2 * na).unwrap());
        }
        let future = Tensor::cat(&[&pad, xn], 2).unwrap(); // x^[1] in the slot of chunk i
        let depth = &chain.depths[0];
        let z = depth.fuse_input(&h_prev, &model.embed_video(&future).unwrap()).unwrap();
        let mut seq = vec![z];
        seq.extend(ctx);
        let seq = Tensor::cat(&seq, 1).unwrap();
        let rest = xs.dims()[1] - nv;
        let mk = Tensor::cat(&[&expand(&tn.proj, b, nv), &mods.narrow(1, nv, rest).unwrap()], 1).unwrap();
        let rope_future =
            RopeTable::new(&Positions::video(f, gh, gw, m as f64), cfg.head_dim(), cfg.rope_theta, &dev()).unwrap();
        let rope_k = RopeTable::cat(&[&rope_future, &rope.narrow(nv, rest).unwrap()]).unwrap();
        let mk = TokenMod::uniform(mk, 1).unwrap();
        let inp = BlockInputs { text, m: &mk, rope: &rope_k, mask: Some(&mask), consts: None };
        let out = run_blocks(&depth.blocks, &seq, &inp, &StackRun::default()).unwrap().hidden;
        let vn = model.head.video(&out.narrow(1, at, n).unwrap(), &per_token_time(&tn.temb, b, n)).unwrap();
        unpatchify(&vn, c, m, h, w, 2, 2).unwrap()
    });
    (v, v_next)
}

/// The full recomputation with optional CFG (`v_u + s·(v_c − v_u)`, zero text).
#[allow(clippy::too_many_arguments)]
fn reference(
    model: &WanModel,
    sc: &SampleConfig,
    clean: &Tensor,
    cond: &Conditioning,
    x: &Tensor,
    x_next: Option<&Tensor>,
    sigma: f64,
) -> (Tensor, Option<Tensor>) {
    let run = |text: Option<&Tensor>| {
        reference_branch(model, sc.chunk_size, sc.window, clean, cond.actions.as_ref(), text, x, x_next, sigma)
    };
    let (vc, nc) = run(cond.text.as_ref());
    match sc.cfg_scale {
        None => (vc, nc),
        Some(s) => {
            let zt = cond.text.as_ref().unwrap().zeros_like().unwrap();
            let (vu, nu) = run(Some(&zt));
            let g = |c: &Tensor, u: &Tensor| (u + ((c - u).unwrap() * s).unwrap()).unwrap();
            (g(&vc, &vu), nc.zip(nu).map(|(c, u)| g(&c, &u)))
        }
    }
}

fn setup(frames: usize) -> (ModelConfig, WanModel, Conditioning) {
    let cfg = ModelConfig::tiny();
    let model = model(&cfg, 3);
    let cond = Conditioning {
        text: Some(randn(&[B, cfg.text_len, cfg.text_dim], 11)),
        actions: Some(randn(&[B, frames, cfg.actions_per_frame, cfg.action_dim], 12)),
    };
    (cfg, model, cond)
}

/// Velocity by velocity: commit context, then for each next chunk compare the
/// cached velocity (and MCP velocity) with the full recomputation, then
/// commit some latents for it (two chunks at a time in parallel mode).
fn check_velocities(mode: Mode, window: usize, cfg_scale: Option<f64>) {
    let m = 2;
    let (cfg, model, cond) = setup(16);
    let sc = SampleConfig { chunk_size: m, window, cfg_scale, mode, ..SampleConfig::default() };
    let mut r = Rollout::new(&model, &sc, &cond, B, H, W).unwrap();
    let mut clean = randn(&[B, cfg.latent_channels, 2 * m, H, W], 20); // 2 context chunks
    r.commit(&clean).unwrap();
    let two = mode == Mode::Parallel;
    let mut worst = 0f32;
    for (step, sigma) in [0.93, 0.5, 0.12].into_iter().enumerate() {
        let x = randn(&[B, cfg.latent_channels, m, H, W], 30 + step as u64);
        let xn = two.then(|| randn(&[B, cfg.latent_channels, m, H, W], 40 + step as u64));
        let (v, vn) = r.velocity(&x, xn.as_ref(), sigma).unwrap();
        let (rv, rvn) = reference(&model, &sc, &clean, &cond, &x, xn.as_ref(), sigma);
        let d = max_diff(&v, &rv);
        assert!(
            d < TOL,
            "{mode:?} window {window} cfg {cfg_scale:?} chunk {}: velocity differs by {d}",
            r.committed_chunks()
        );
        worst = worst.max(d);
        assert_eq!(vn.is_some(), two);
        if let (Some(vn), Some(rvn)) = (vn, rvn) {
            let d = max_diff(&vn, &rvn);
            assert!(d < TOL, "{mode:?} window {window}: MCP velocity differs by {d}");
            worst = worst.max(d);
        }
        let n = if two { 2 } else { 1 };
        let new = randn(&[B, cfg.latent_channels, n * m, H, W], 50 + step as u64);
        r.commit(&new).unwrap();
        clean = Tensor::cat(&[&clean, &new], 2).unwrap();
    }
    eprintln!("{mode:?} window {window} cfg {cfg_scale:?}: worst difference {worst:e}");
}

#[test]
fn standard_velocity_equals_full_recompute() {
    check_velocities(Mode::Standard, 64, None);
}

#[test]
fn parallel_velocities_equal_full_recompute() {
    check_velocities(Mode::Parallel, 64, None);
}

#[test]
fn window_and_eviction_match_the_training_mask() {
    // window 3: a noisy chunk sees the clean video of one chunk back and two action blocks
    check_velocities(Mode::Standard, 3, None);
    check_velocities(Mode::Parallel, 3, None);
}

#[test]
fn eviction_bounds_the_cache() {
    let (cfg, model, cond) = setup(16);
    let sc = SampleConfig { chunk_size: 2, window: 3, ..SampleConfig::default() };
    let mut r = Rollout::new(&model, &sc, &cond, B, H, W).unwrap();
    let per_chunk = 2 * (H / 2) * (W / 2) + 2 * cfg.actions_per_frame;
    for i in 0..6 {
        r.commit(&randn(&[B, cfg.latent_channels, 2, H, W], i)).unwrap();
        // keys within 3 blocks of the next query block 2(i+1): blocks 2i−1 .. 2i+1
        assert!(r.cache_tokens() <= 2 * per_chunk, "chunk {i}: {} cached tokens", r.cache_tokens());
    }
}

#[test]
fn cfg_velocities_equal_two_full_recomputes() {
    check_velocities(Mode::Standard, 64, Some(3.0));
    check_velocities(Mode::Parallel, 64, Some(3.0));
}

/// A whole rollout recomputing the full sequence at every Euler step.
fn reference_rollout(
    model: &WanModel,
    sc: &SampleConfig,
    context: &Tensor,
    cond: &Conditioning,
    chunks: usize,
) -> Tensor {
    let (b, c, _, h, w) = context.dims5().unwrap();
    let m = sc.chunk_size;
    let noise = |chunk: usize| {
        let per = c * m * h * w;
        let v: Vec<f32> = (0..b)
            .flat_map(|s| {
                Rng::keyed(sc.seed, &[SAMPLE_NOISE, sc.first_sample + s as u64, chunk as u64]).normals_f32(per)
            })
            .collect();
        Tensor::from_vec(v, (b, c, m, h, w), &dev()).unwrap()
    };
    let sig = euler_sigmas(sc.shift, sc.steps);
    let mut clean = context.clone();
    let mut out = vec![];
    for n in sc.plan(chunks) {
        let i = clean.dims()[2] / m;
        let mut x = noise(i);
        let mut xn = (n == 2).then(|| noise(i + 1));
        for s in 0..sc.steps {
            let (v, vn) = reference(model, sc, &clean, cond, &x, xn.as_ref(), sig[s]);
            let dt = sig[s + 1] - sig[s];
            x = (x + (v * dt).unwrap()).unwrap();
            xn = xn.zip(vn).map(|(a, v)| (a + (v * dt).unwrap()).unwrap());
        }
        let new = match xn {
            Some(xn) => Tensor::cat(&[x, xn], 2).unwrap(),
            None => x,
        };
        clean = Tensor::cat(&[&clean, &new], 2).unwrap();
        out.push(new);
    }
    Tensor::cat(&out, 2).unwrap()
}

fn check_rollout(mode: Mode, chunks: usize, cfg_scale: Option<f64>) {
    let (cfg, model, cond) = setup(16);
    let sc = SampleConfig { chunk_size: 2, steps: 3, mode, cfg_scale, seed: 5, ..SampleConfig::default() };
    let context = randn(&[B, cfg.latent_channels, 2, H, W], 60);
    let got = generate(&model, &sc, &context, &cond, chunks).unwrap();
    assert_eq!(got.latents.dims(), &[B, cfg.latent_channels, chunks * 2, H, W]);
    let want = reference_rollout(&model, &sc, &context, &cond, chunks);
    let d = max_diff(&got.latents, &want);
    assert!(d < TOL, "{mode:?} rollout of {chunks} chunks differs from the full recompute by {d}");
}

#[test]
fn standard_rollout_equals_full_recompute() {
    check_rollout(Mode::Standard, 3, None);
}

#[test]
fn parallel_rollout_equals_full_recompute() {
    // 5 chunks: two parallel trajectories and a last single chunk
    check_rollout(Mode::Parallel, 5, None);
}

#[test]
fn cfg_rollouts_equal_full_recompute() {
    check_rollout(Mode::Standard, 2, Some(2.0));
    check_rollout(Mode::Parallel, 2, Some(2.0));
}
