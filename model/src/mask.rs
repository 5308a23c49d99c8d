//! The teacher-forcing block mask (DESIGN §3 "Attention mask"; paper
//! Appendix A; LingBot-VA `FlexAttnFunc._get_mask_mod`).
//!
//! Each token has a block id b (video `2c`, action `2c+1`, with chunk
//! `c = frame / M`) and is either noisy or clean. A query q may attend a key k iff
//! - clean→clean: `b_k ≤ b_q`; noisy→clean: `b_k < b_q`; noisy→noisy: `b_k == b_q`;
//! - clean→noisy: never;
//! - and `|b_q − b_k| ≤ window`.
//!
//! Built once per step and shared by the main model and every MCP depth.

use std::sync::OnceLock;

use candle_core::{Device, Result as CResult, Tensor};

/// Block id and noise flag of one token.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TokenTag {
    pub block: i64,
    pub noisy: bool,
}

impl TokenTag {
    /// The tag of a token of latent frame `frame` at chunk size `m`: block
    /// `2c` for video, `2c + 1` for actions, with chunk `c = frame / m`.
    pub fn of_frame(frame: usize, m: usize, action: bool, noisy: bool) -> Self {
        Self { block: 2 * (frame / m) as i64 + action as i64, noisy }
    }

    /// One u32 per token for the fused attention kernel: `block·2 + noisy`.
    pub fn code(&self) -> u32 {
        (self.block as u32) * 2 + self.noisy as u32
    }
}

/// Tags of `per_frame` tokens of each latent frame of `frames`, frame-major
/// (a stream's tokens in sequence order).
pub fn frame_tags(
    frames: std::ops::Range<usize>,
    per_frame: usize,
    m: usize,
    action: bool,
    noisy: bool,
) -> Vec<TokenTag> {
    frames.flat_map(|f| std::iter::repeat_n(TokenTag::of_frame(f, m, action, noisy), per_frame)).collect()
}

/// The mask rule for one (query, key) pair.
pub fn allowed(q: TokenTag, k: TokenTag, window: usize) -> bool {
    let rule = match (q.noisy, k.noisy) {
        (false, false) => k.block <= q.block,
        (true, false) => k.block < q.block,
        (true, true) => k.block == q.block,
        (false, true) => false,
    };
    rule && (q.block - k.block).unsigned_abs() as usize <= window
}

/// Token counts of a training sequence
/// `[noisy video | clean video | noisy action | clean action]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SequenceLayout {
    /// Latent frames F.
    pub frames: usize,
    /// Video tokens per latent frame (H/ph · W/pw).
    pub video_per_frame: usize,
    /// Action tokens per latent frame A (0 = no action stream).
    pub actions_per_frame: usize,
}

impl SequenceLayout {
    /// Video tokens of one copy (noisy or clean): F·h·w.
    pub fn video_tokens(&self) -> usize {
        self.frames * self.video_per_frame
    }
    /// Action tokens of one copy: F·A.
    pub fn action_tokens(&self) -> usize {
        self.frames * self.actions_per_frame
    }
    /// Total sequence length 2·(F·h·w + F·A).
    pub fn len(&self) -> usize {
        2 * (self.video_tokens() + self.action_tokens())
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Tags of every token in sequence order, for chunk size `m`.
    pub fn tags(&self, m: usize) -> Vec<TokenTag> {
        let mut tags = Vec::with_capacity(self.len());
        for (action, per_frame) in [(false, self.video_per_frame), (true, self.actions_per_frame)] {
            for noisy in [true, false] {
                tags.extend(frame_tags(0..self.frames, per_frame, m, action, noisy));
            }
        }
        tags
    }
}

/// A boolean attention mask over query and key tags.
#[derive(Clone, Debug, PartialEq)]
pub struct BlockMask {
    pub queries: usize,
    pub keys: usize,
    /// Row-major `queries × keys`; true = may attend.
    pub allowed: Vec<bool>,
}

impl BlockMask {
    /// Mask between arbitrary query and key tags.
    pub fn from_tags(q: &[TokenTag], k: &[TokenTag], window: usize) -> Self {
        let mut allowed = Vec::with_capacity(q.len() * k.len());
        for &qt in q {
            allowed.extend(k.iter().map(|&kt| self::allowed(qt, kt, window)));
        }
        Self { queries: q.len(), keys: k.len(), allowed }
    }

    /// The training mask of `layout` at chunk size `m` and `window`.
    pub fn training(layout: &SequenceLayout, m: usize, window: usize) -> Self {
        let tags = layout.tags(m);
        Self::from_tags(&tags, &tags, window)
    }

    pub fn get(&self, q: usize, k: usize) -> bool {
        self.allowed[q * self.keys + k]
    }

    /// Additive mask `(queries, keys)`: 0 where allowed, −∞ elsewhere (f32).
    pub fn additive(&self, device: &Device) -> CResult<Tensor> {
        let v: Vec<f32> = self.allowed.iter().map(|&a| if a { 0.0 } else { f32::NEG_INFINITY }).collect();
        Tensor::from_vec(v, (self.queries, self.keys), device)
    }

    /// Fraction of (query, key) pairs allowed (for FLOP accounting).
    pub fn density(&self) -> f64 {
        self.allowed.iter().filter(|&&a| a).count() as f64 / self.allowed.len().max(1) as f64
    }
}

/// An attention mask as the model passes it around: the tags it is made of,
/// with the additive `(Lq, Lk)` tensor (composite attention) and the device
/// tag vectors (fused attention) each built on first use, once per step.
#[derive(Clone, Debug)]
pub struct AttnMask {
    pub q: Vec<TokenTag>,
    pub k: Vec<TokenTag>,
    pub window: usize,
    device: Device,
    additive: OnceLock<Tensor>,
    codes: OnceLock<(Tensor, Tensor)>,
}

impl AttnMask {
    pub fn new(q: Vec<TokenTag>, k: Vec<TokenTag>, window: usize, device: &Device) -> Self {
        Self { q, k, window, device: device.clone(), additive: OnceLock::new(), codes: OnceLock::new() }
    }

    /// The training mask of `layout` at chunk size `m` (queries = keys).
    pub fn training(layout: &SequenceLayout, m: usize, window: usize, device: &Device) -> Self {
        let t = layout.tags(m);
        Self::new(t.clone(), t, window, device)
    }

    /// Additive `(Lq, Lk)` f32: 0 allowed, −∞ masked.
    pub fn additive(&self) -> CResult<&Tensor> {
        if let Some(t) = self.additive.get() {
            return Ok(t);
        }
        let t = BlockMask::from_tags(&self.q, &self.k, self.window).additive(&self.device)?;
        Ok(self.additive.get_or_init(|| t))
    }

    /// `(q codes (Lq,), k codes (Lk,))` u32 on the device.
    pub fn codes(&self) -> CResult<&(Tensor, Tensor)> {
        if let Some(t) = self.codes.get() {
            return Ok(t);
        }
        let q: Vec<u32> = self.q.iter().map(|t| t.code()).collect();
        let k: Vec<u32> = self.k.iter().map(|t| t.code()).collect();
        let (nq, nk) = (q.len(), k.len());
        let t = (Tensor::from_vec(q, nq, &self.device)?, Tensor::from_vec(k, nk, &self.device)?);
        Ok(self.codes.get_or_init(|| t))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const W: usize = 64;
    fn noisy(b: i64) -> TokenTag {
        TokenTag { block: b, noisy: true }
    }
    fn clean(b: i64) -> TokenTag {
        TokenTag { block: b, noisy: false }
    }

    #[test]
    fn truth_table_of_each_rule() {
        // clean→clean: same or earlier blocks
        assert!(allowed(clean(2), clean(2), W));
        assert!(allowed(clean(2), clean(0), W));
        assert!(allowed(clean(2), clean(1), W)); // clean action of chunk 0
        assert!(!allowed(clean(2), clean(3), W));
        // noisy→clean: strictly earlier blocks
        assert!(allowed(noisy(2), clean(0), W));
        assert!(allowed(noisy(2), clean(1), W));
        assert!(!allowed(noisy(2), clean(2), W), "no leak of the current chunk's ground truth");
        // noisy actions of chunk c (2c+1) see clean video of chunk c (inverse dynamics)
        assert!(allowed(noisy(3), clean(2), W));
        assert!(!allowed(noisy(3), clean(3), W));
        // noisy→noisy: same block only
        assert!(allowed(noisy(2), noisy(2), W));
        assert!(!allowed(noisy(2), noisy(0), W));
        assert!(!allowed(noisy(2), noisy(3), W), "noisy video does not see its noisy actions");
        assert!(!allowed(noisy(3), noisy(2), W));
        // clean→noisy: never
        for b in 0..4 {
            assert!(!allowed(clean(2), noisy(b), W));
        }
    }

    #[test]
    fn window_limits_block_distance() {
        assert!(allowed(clean(10), clean(6), 4));
        assert!(!allowed(clean(10), clean(5), 4));
        assert!(allowed(noisy(10), clean(6), 4));
        assert!(!allowed(noisy(10), clean(4), 4));
    }

    #[test]
    fn layout_tags_follow_chunks() {
        let l = SequenceLayout { frames: 4, video_per_frame: 2, actions_per_frame: 1 };
        assert_eq!(l.len(), 2 * (8 + 4));
        let t = l.tags(2);
        // noisy video: frames 0,1 -> block 0; frames 2,3 -> block 2
        assert_eq!(t[0], noisy(0));
        assert_eq!(t[3], noisy(0));
        assert_eq!(t[4], noisy(2));
        assert_eq!(t[8], clean(0));
        assert_eq!(t[16], noisy(1)); // noisy action, frame 0
        assert_eq!(t[18], noisy(3)); // noisy action, frame 2
        assert_eq!(t[20], clean(1));
        let m = BlockMask::training(&l, 2, W);
        // noisy video frame 2 (chunk 1) sees clean video frame 0 (index 8), not frame 2 (index 12)
        assert!(m.get(4, 8));
        assert!(!m.get(4, 12));
        // every token can attend at least itself
        assert!((0..l.len()).all(|i| m.get(i, i)));
        let add = m.additive(&Device::Cpu).unwrap();
        assert_eq!(add.dims(), &[24, 24]);
    }
}
