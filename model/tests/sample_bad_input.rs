//! Bad input to inference gets an error that says what is wrong, with the
//! expected and actual values — never a panic.

mod common;

use candle_core::{DType, Tensor};
use common::*;
use nf_model::sample::{generate, load_for_inference, Conditioning, Mode, SampleConfig};
use nf_model::ModelConfig;

struct Case {
    cfg: ModelConfig,
    sc: SampleConfig,
    context: Tensor,
    cond: Conditioning,
    chunks: usize,
}

impl Case {
    fn good() -> Self {
        let cfg = ModelConfig::tiny();
        let cond = Conditioning {
            text: Some(zeros(&[1, cfg.text_len, cfg.text_dim])),
            actions: Some(zeros(&[1, 8, cfg.actions_per_frame, cfg.action_dim])),
        };
        Self {
            context: zeros(&[1, 4, 2, 4, 4]),
            cond,
            sc: SampleConfig { steps: 1, ..SampleConfig::default() },
            chunks: 2,
            cfg,
        }
    }

    fn err(&self) -> String {
        let model = model(&self.cfg, 0);
        generate(&model, &self.sc, &self.context, &self.cond, self.chunks).unwrap_err().to_string()
    }
}

#[test]
fn the_good_case_runs() {
    let c = Case::good();
    generate(&model(&c.cfg, 0), &c.sc, &c.context, &c.cond, c.chunks).unwrap();
}

#[test]
fn zero_chunks() {
    let e = Case { chunks: 0, ..Case::good() }.err();
    assert!(e.contains("K = 0"), "{e}");
}

#[test]
fn context_shorter_than_one_chunk() {
    let e = Case { context: zeros(&[1, 4, 1, 4, 4]), ..Case::good() }.err();
    assert!(e.contains("1 latent frames") && e.contains("shorter than one chunk of M = 2"), "{e}");
    let e = Case { context: zeros(&[1, 4, 3, 4, 4]), ..Case::good() }.err();
    assert!(e.contains("3 latent frames") && e.contains("whole number of chunks"), "{e}");
}

#[test]
fn chunk_size_outside_the_trained_range() {
    let mut c = Case::good();
    c.sc.chunk_size = 5;
    c.context = zeros(&[1, 4, 5, 4, 4]);
    let e = c.err();
    assert!(e.contains("M = 5") && e.contains("1..=4"), "{e}");
    c.sc.chunk_size = 0;
    assert!(c.err().contains("M = 0"));
}

#[test]
fn zero_steps_and_window() {
    let mut c = Case::good();
    c.sc.steps = 0;
    assert!(c.err().contains("steps = 0"));
    let mut c = Case::good();
    c.sc.window = 0;
    assert!(c.err().contains("window = 0"));
}

#[test]
fn wrong_context_channels_and_grid() {
    let e = Case { context: zeros(&[1, 3, 2, 4, 4]), ..Case::good() }.err();
    assert!(e.contains("context") && e.contains("C=4") && e.contains("[1, 3, 2, 4, 4]"), "{e}");
    let e = Case { context: zeros(&[1, 4, 2, 5, 4]), ..Case::good() }.err();
    assert!(e.contains("5×4") && e.contains("patch 2×2"), "{e}");
}

#[test]
fn text_and_action_shapes() {
    let mut c = Case::good();
    c.cond.text = Some(zeros(&[1, 3, 16]));
    let e = c.err();
    assert!(e.contains("text") && e.contains("[1, 4, 16]") && e.contains("[1, 3, 16]"), "{e}");
    let mut c = Case::good();
    c.cond.text = None;
    assert!(c.err().contains("no text embedding"), "{}", c.err());
    let mut c = Case::good();
    c.cond.actions = Some(zeros(&[1, 8, 2, 5]));
    let e = c.err();
    assert!(e.contains("actions") && e.contains("[1, F, 2, 4]") && e.contains("[1, 8, 2, 5]"), "{e}");
    // no actions for an action model: world-action mode, which generates them (tests/sample_world_action.rs)
    let mut c = Case::good();
    c.cond.actions = None;
    let g = generate(&model(&c.cfg, 0), &c.sc, &c.context, &c.cond, c.chunks).unwrap();
    assert_eq!(g.actions.unwrap().dims(), &[1, 2 + 2 * 2, 2, 4]);
    // 2 context frames + 1 committed chunk of 2 need 4 frames of actions
    let mut c = Case::good();
    c.cond.actions = Some(zeros(&[1, 3, 2, 4]));
    let e = c.err();
    assert!(e.contains("actions cover 3 frames") && e.contains("commits 4"), "{e}");
}

#[test]
fn mode_and_cfg_need_what_the_model_has() {
    let mut c = Case::good();
    c.cfg.mcp.depths = 0;
    c.sc.mode = Mode::Parallel;
    assert!(c.err().contains("mcp.depths = 0"), "{}", c.err());
    let mut c = Case::good();
    c.cfg.text_dim = 0;
    c.cond.text = None;
    c.sc.cfg_scale = Some(2.0);
    assert!(c.err().contains("no text conditioning"), "{}", c.err());
}

#[test]
fn checkpoint_that_does_not_match_the_config() {
    let cfg = ModelConfig::tiny();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    model(&cfg, 0).params.save_safetensors(&path).unwrap();
    let load = |c: &ModelConfig, mode| {
        load_for_inference(c, &path, mode, DType::F32, &dev()).map(|_| ()).unwrap_err().to_string()
    };
    // another width: the first tensor that differs, with both shapes
    let mut wide = cfg.clone();
    wide.dim = 32;
    wide.ffn_dim = 64;
    let e = load(&wide, Mode::Standard);
    assert!(e.contains("shape") && e.contains("64") && e.contains("32"), "{e}");
    // a config without MCP on an MCP checkpoint: the MCP tensors are unexpected
    let mut no_mcp = cfg.clone();
    no_mcp.mcp.depths = 0;
    let e = load(&no_mcp, Mode::Standard);
    assert!(e.contains("unexpected tensors") && e.contains("mcp_"), "{e}");
    // more layers than the checkpoint has
    let mut deep = cfg.clone();
    deep.layers = 5;
    let e = load(&deep, Mode::Parallel);
    assert!(e.contains("blocks.4") && e.contains("missing"), "{e}");
    // a missing file
    let e = load_for_inference(&cfg, &dir.path().join("nope.safetensors"), Mode::Standard, DType::F32, &dev())
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains("nope.safetensors"), "{e}");
}

#[test]
fn conditioning_the_model_does_not_take() {
    let mut c = Case::good();
    c.cfg.text_dim = 0;
    let e = c.err();
    assert!(e.contains("has no text conditioning"), "{e}");
    let mut c = Case::good();
    c.cfg.action_dim = 0;
    let e = c.err();
    assert!(e.contains("video-only"), "{e}");
}

#[test]
fn more_chunks_than_the_cache_may_hold() {
    // 1 context + 4 chunks of M = 2 with an unlimited window keep 10 frames
    let mut c = Case { chunks: 4, ..Case::good() };
    c.cond.actions = Some(zeros(&[1, 10, 2, 4]));
    c.sc.max_cache_frames = Some(6);
    let e = c.err();
    assert!(e.contains("1 context + 4 generated chunks") && e.contains("10 latent frames"), "{e}");
    assert!(e.contains("max_cache_frames = 6"), "{e}");
    // a window of 4 blocks keeps 3 chunks in view: 6 frames fit
    c.sc.window = 4;
    generate(&model(&c.cfg, 0), &c.sc, &c.context, &c.cond, c.chunks).unwrap();
    c.sc.max_cache_frames = Some(0);
    assert!(c.err().contains("max_cache_frames = 0"), "{}", c.err());
}
