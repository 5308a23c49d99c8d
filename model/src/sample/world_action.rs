//! World-action mode (see the module doc of [`super`]): a chunk's actions
//! decoded from its committed video, then committed.

use candle_core::{DType, Tensor};

use super::{expand, frame_tags, Actions, PassInputs, Rollout};
use crate::error::{expect_shape, ModelError, Result};
use crate::layers::{run_blocks, GroupMap, HeadTime, Positions, RopeTable, StackRun, TokenMod};
use crate::schedule::{euler_sigmas, TIMESTEP_SCALE};

impl Rollout<'_> {
    /// Commits the generated actions `a0 (B, M, A, action_dim)` of the last
    /// committed video chunk (world-action mode).
    pub fn commit_actions(&mut self, a0: &Tensor) -> Result<()> {
        if !self.generates_actions() {
            return Err(ModelError::Input(
                "commit_actions outside world-action mode (actions are given or absent)".into(),
            ));
        }
        expect_shape("committed actions", a0.dims(), &self.action_chunk_shape())?;
        if self.action_frames + self.cfg.chunk_size != self.video_frames {
            return Err(ModelError::Input(format!(
                "actions of frames {}..{} committed, but the video is committed up to frame {}",
                self.action_frames,
                self.action_frames + self.cfg.chunk_size,
                self.video_frames
            )));
        }
        self.commit_tokens(None, Some(a0))
    }

    /// The velocity of the actions of the last committed video chunk (world-
    /// action mode) at noise level `sigma` from their noisy values
    /// `a (B, M, A, action_dim)`: noisy action tokens of block `2c+1`, which
    /// see the clean video of chunk c (inverse dynamics). f32, CFG applied.
    pub fn action_velocity(&mut self, a: &Tensor, sigma: f64) -> Result<Tensor> {
        let model = self.model;
        let mc = &model.cfg;
        let m = self.cfg.chunk_size;
        expect_shape("noisy actions", a.dims(), &self.action_chunk_shape())?;
        let ace = match (&self.actions, &model.condition_embedder_action) {
            (Actions::Generated, Some(ace)) => ace,
            _ => return Err(ModelError::Input("action velocity outside world-action mode".into())),
        };
        if self.action_frames + m != self.video_frames {
            return Err(ModelError::Input(format!(
                "denoising the actions of frames {}..{} needs that chunk's video committed (committed up to frame {})",
                self.action_frames,
                self.action_frames + m,
                self.video_frames
            )));
        }
        let fa0 = self.action_frames;
        let (bx, dev) = (self.bx, model.device().clone());
        let n = m * mc.actions_per_frame;
        let tc = ace.time(&[TIMESTEP_SCALE * sigma])?;
        let at = (self.video_frames, self.main.tags.len(), true);
        if self.pass_inputs.as_ref().is_none_or(|p| p.at != at) {
            let tags = frame_tags(fa0..fa0 + m, mc.actions_per_frame, m, true, true);
            let pos = Positions::actions(m, mc.actions_per_frame, fa0 as f64);
            let rope = RopeTable::new(&pos, mc.head_dim(), mc.rope_theta, &dev)?;
            let mask = self.main.mask(&tags, self.cfg.window, &dev);
            self.pass_inputs = Some(PassInputs { at, rope, mask, mcp: None, groups: GroupMap::new(vec![n], &dev) });
        }
        let p = self.pass_inputs.as_ref().expect("built above");
        let mods = TokenMod::new(expand(&tc.proj, bx, 1)?, p.groups.clone()); // one group: the chunk's actions
        let temb = HeadTime { temb: expand(&tc.temb, bx, 1)?, groups: p.groups.clone() };
        let tokens = model.embed_actions(&self.dup(a)?)?; // (bx, n, D)
        let inp = self.per_block.inputs(false, &mods, &p.rope, &p.mask);
        let run = StackRun { past: self.main.past_for(n)?, ..Default::default() };
        let out = run_blocks(&model.blocks, &tokens, &inp, &run)?;
        self.counts.action_denoise += 1;
        let v = model.head.action(&out.hidden, &temb)?.reshape((bx, m, mc.actions_per_frame, mc.action_dim))?;
        Ok(self.guide(v.to_dtype(DType::F32)?.detach())?)
    }

    /// The actions of the last committed video chunk (world-action mode):
    /// one trajectory of `steps` Euler steps on the action sigmas
    /// (`action_shift`) from the keyed action noise. Nothing is committed.
    pub fn denoise_actions(&mut self) -> Result<Tensor> {
        let chunk = self.action_frames / self.cfg.chunk_size;
        let mut a = self.initial_action_noise(chunk)?;
        let sig = euler_sigmas(self.cfg.action_shift, self.cfg.steps);
        for s in 0..self.cfg.steps {
            let v = self.action_velocity(&a, sig[s])?;
            a = (a + (v * (sig[s + 1] - sig[s]))?)?;
        }
        Ok(a)
    }

    /// Commits video chunks `x0 (B, C, n·M, H, W)`; in world-action mode
    /// chunk by chunk, each followed by its decoded actions (committed
    /// unless `last_actions_pending`, for the final chunk of a rollout,
    /// whose actions nothing follows). Returns the decoded actions
    /// `(B, n·M, A, action_dim)` (world-action mode).
    pub(super) fn advance(&mut self, x0: &Tensor, commit_last_actions: bool) -> Result<Option<Tensor>> {
        if !self.generates_actions() {
            self.commit(x0)?;
            return Ok(None);
        }
        let m = self.cfg.chunk_size;
        let n = x0.dims()[2] / m;
        let mut decoded = Vec::with_capacity(n);
        for j in 0..n {
            self.commit(&x0.narrow(2, j * m, m)?)?;
            let a = self.denoise_actions()?;
            if j + 1 < n || commit_last_actions {
                self.commit_actions(&a)?;
            }
            decoded.push(a);
        }
        Ok(Some(Tensor::cat(&decoded, 1)?))
    }

    /// The last chunk's video is committed only to decode its actions
    /// (world-action mode); without actions to decode nothing is committed.
    pub(super) fn finish(&mut self, x0: &Tensor) -> Result<Option<Tensor>> {
        if self.generates_actions() {
            self.advance(x0, false)
        } else {
            Ok(None)
        }
    }
}
