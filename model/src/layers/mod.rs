//! Layers of the network, one concept per file.
//!
//! - `linear`     — Linear with bias, Xavier or normal init
//! - `embeddings` — patchify, patch/time/text embedders
//! - `rope3d`     — 3D rotary positions (frame/height/width), fractional action frames
//! - `attention`  — q/k/v/o with q/k RMSNorm and RoPE; self (masked, cacheable) and cross
//! - `modulation` — compact per-group adaLN modulation and the token → group map
//! - `block`      — the Wan block with per-token adaLN modulation, and the one loop over a stack of blocks
//! - `head`       — the shared modulated output heads

pub mod attention;
pub mod block;
pub mod embeddings;
pub mod head;
pub mod linear;
pub mod modulation;
pub mod rope3d;

pub use attention::{Attention, CrossText, KeyValue};
pub use block::{run_blocks, BlockConsts, BlockInputs, BlocksText, StackOut, StackRun, WanBlock};
pub use embeddings::{patchify, sinusoidal, unpatchify, ConditionEmbedder, TimeCond};
pub use head::{Head, HeadTime};
pub use linear::Linear;
pub use modulation::{BlockMod, GroupMap, TokenMod};
pub use rope3d::{Positions, RopeTable};
