//! Which kernels the CUDA path uses: the `[kernels]` section of a run
//! config, applied once per process ([`configure`]) before the device is
//! opened. The switches exist to A/B a kernel against the path it replaced
//! (composite candle ops, candle's matmul, per-tensor launches, the driver's
//! default pool; `atomic_dq` the other way round: the atomic flash backward
//! against the deterministic one; `flash_mt2` the flash kernels with two
//! 16-row tiles a warp against one; `flash_wgmma` the forward and the
//! deterministic backward on Hopper's warpgroup MMA against mma.sync;
//! `flash_k32` the forward and dQ kernels at head width 128 with 32-key
//! tiles, 3 blocks an SM, against 64-key tiles at 2).
//! Every one is on by default but `atomic_dq` (GPU runs are bit-identical
//! by default), `flash_mt2` (slower than one tile a warp on an H200),
//! `flash_wgmma` (correct on the card, no faster) and `flash_k32` (not yet
//! run on a GPU), and each run prints and records
//! the values it ran with (`--print-config`, the bench's JSON).
//!
//! A process that configures nothing (the examples, `worker bench`, the
//! device checks) takes [`KernelConfig::from_env`]: the defaults with
//! `NF_FUSED`, `NF_LINEAR_LT`, `NF_MULTI_TENSOR`, `NF_POOL_RETAIN`,
//! `NF_ATOMIC_DQ`, `NF_FLASH_MT2`, `NF_FLASH_WGMMA` and `NF_FLASH_K32` applied ("0" turns a
//! switch off, "1" on), as the device scripts set them.

use std::sync::atomic::{AtomicU8, Ordering};

use serde::{Deserialize, Serialize};

/// The kernel switches. Off means the slower reference path, for A/B runs
/// (`atomic_dq`: on is the faster, non-deterministic backward).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct KernelConfig {
    /// The fused CUDA kernels (flash attention, LayerNorm + modulate, gated
    /// residual, RMSNorm + RoPE, GELU); off: candle's composite ops.
    pub fused: bool,
    /// Each Linear as one cuBLASLt GEMM with the bias in its epilogue; off:
    /// candle's matmul and the fused bias add.
    pub linear_lt: bool,
    /// The optimizer phase (norm, AdamW, parameter write-back) in one
    /// launch over every tensor; off: a launch per parameter tensor.
    pub multi_tensor: bool,
    /// The CUDA memory pool keeps freed memory across synchronisations (as
    /// PyTorch's caching allocator does); off: the driver's default, which
    /// gives it back at every synchronisation.
    pub pool_retain: bool,
    /// On: the flash backward adds each key tile's dQ into an f32 buffer
    /// with atomics, in the order the blocks finish (as FlashAttention-2
    /// does), so a GPU step's bits may differ between runs. Off (the
    /// default): the deterministic backward, a second kernel summing dQ over
    /// the key tiles in order (S and dP computed again), the same bits in
    /// every run; on an H200 the attention's forward + backward takes 1.14–1.16×
    /// the atomic one's time (`worker check-kernels`, B = 2, L = 2 176).
    pub atomic_dq: bool,
    /// On: the flash forward and the deterministic dQ kernel give each warp
    /// two 16-row tiles of queries (128-query tiles of 4 warps) wherever
    /// such tiles still give every SM a block (training's forwards;
    /// generation's few queries keep one tile a warp), so each key / value
    /// fragment read from shared memory feeds two MMAs
    /// (`model/kernels/flash_attn.cu`, "two row tiles a warp"). Off by
    /// default: on an H200 the attention alone took 1.2–1.4× as long and
    /// the wan5b 4-layer step moved within noise (BENCHMARKS.md, call \[21\]).
    pub flash_mt2: bool,
    /// On: the flash forward and the deterministic backward (dK/dV and dQ
    /// kernels) at head widths 64 and 128 on Hopper's warpgroup MMA
    /// (`model/kernels/flash_wgmma.cu`, sm_90a: wgmma reads its shared-memory
    /// operands once for the block's 4 warps), where the 64-query (64-key)
    /// kernels would run (not with `flash_mt2`'s taller tiles, nor with
    /// `atomic_dq`). Off by default: on the card its bits equal the mma.sync
    /// kernels' and its step is no faster (wan5b 4 layers: 281.0 against
    /// 282.9 ms on an H200, call \[23\]; 287.7 against 280.8 on an H100
    /// once the kernels' shared code was cut, call \[26\]).
    pub flash_wgmma: bool,
    /// On: at head width 128, the flash forward and the deterministic dQ
    /// kernel with one 16-row tile a warp take 32-key tiles, not 64
    /// (`nf_flash_fwd_k32_d128`, `nf_flash_bwd_dq_k32_d128`): 168 registers
    /// and 51 / 68 KB of shared memory, so 3 blocks (12 warps) share an SM
    /// where the 64-key kernels' 85 / 104 KB allow 2, for kernels bound by
    /// latency at 8 warps an SM (call \[26\]). Not with `flash_mt2`'s taller
    /// tiles nor `flash_wgmma`. Off by default: checked on the CPU's warp
    /// simulator only, not yet timed on a GPU.
    pub flash_k32: bool,
}

impl Default for KernelConfig {
    fn default() -> Self {
        Self {
            fused: true,
            linear_lt: true,
            multi_tensor: true,
            pool_retain: true,
            atomic_dq: false,
            flash_mt2: false,
            flash_wgmma: false,
            flash_k32: false,
        }
    }
}

/// The environment variable of each switch, in field order.
pub const ENV_VARS: [&str; 8] = [
    "NF_FUSED",
    "NF_LINEAR_LT",
    "NF_MULTI_TENSOR",
    "NF_POOL_RETAIN",
    "NF_ATOMIC_DQ",
    "NF_FLASH_MT2",
    "NF_FLASH_WGMMA",
    "NF_FLASH_K32",
];

impl KernelConfig {
    /// The defaults with [`ENV_VARS`] applied: a variable set to "0" turns
    /// its switch off, any other value on; an unset one leaves the default.
    pub fn from_env() -> Self {
        Self::from_vars(|name| std::env::var(name).ok())
    }

    /// [`Self::from_env`] over any source of variables.
    pub fn from_vars(get: impl Fn(&str) -> Option<String>) -> Self {
        let d = Self::default().as_array();
        let v: Vec<bool> = ENV_VARS.iter().zip(d).map(|(name, d)| get(name).map_or(d, |v| v != "0")).collect();
        Self::from_array(&v)
    }

    fn as_array(&self) -> [bool; 8] {
        [
            self.fused,
            self.linear_lt,
            self.multi_tensor,
            self.pool_retain,
            self.atomic_dq,
            self.flash_mt2,
            self.flash_wgmma,
            self.flash_k32,
        ]
    }

    fn from_array(v: &[bool]) -> Self {
        Self {
            fused: v[0],
            linear_lt: v[1],
            multi_tensor: v[2],
            pool_retain: v[3],
            atomic_dq: v[4],
            flash_mt2: v[5],
            flash_wgmma: v[6],
            flash_k32: v[7],
        }
    }
}

/// 0: not configured; 1: off; 2: on.
static SWITCHES: [AtomicU8; 8] = [const { AtomicU8::new(0) }; 8];

/// Sets the switches for this process (the kernels are chosen per process:
/// every rank of a job and every op of a step use the same ones).
pub fn configure(k: &KernelConfig) {
    for (s, on) in SWITCHES.iter().zip(k.as_array()) {
        s.store(1 + on as u8, Ordering::Relaxed);
    }
}

/// The switches in effect: those [`configure`]d, else [`KernelConfig::from_env`].
pub fn current() -> KernelConfig {
    static ENV: std::sync::OnceLock<KernelConfig> = std::sync::OnceLock::new();
    let env = ENV.get_or_init(KernelConfig::from_env).as_array();
    let v: Vec<bool> = SWITCHES
        .iter()
        .zip(env)
        .map(|(s, e)| match s.load(Ordering::Relaxed) {
            1 => false,
            2 => true,
            _ => e,
        })
        .collect();
    KernelConfig::from_array(&v)
}

/// How many key ranges a flash-attention forward of `blocks` query-tile
/// blocks (B·H·⌈Lq/64⌉) over `key_tiles` 64-key tiles splits into on a card
/// of `sms` SMs (split-KV, `nf_model::cuda::flash::KvSplits::ByShape`): one
/// unless the query tiles leave most of the card idle — a chunk's queries
/// against a long cache in generation — then enough for about two blocks
/// an SM, each range at least 2 key tiles, at most 16. Training's forwards
/// fill the card and are never split.
pub fn flash_kv_splits(blocks: usize, key_tiles: usize, sms: usize) -> usize {
    if blocks >= sms || key_tiles < 4 {
        1
    } else {
        (2 * sms).div_ceil(blocks).min(key_tiles / 2).min(16)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The split-KV rule on an H100 (132 SMs): a training forward of the
    /// small preset (B = 2, L = 2176, 16 heads: 34 query tiles) and of
    /// wan5b's 24 heads at B = 1 are never split; a standard-mode pass (240 +
    /// 32 tokens, B = 1: 5 query tiles × 16 heads) over the small bench's last
    /// cache (1 360 keys) is split 4 ways, with CFG (B = 2: 160 blocks) not;
    /// a short cache or a tiny card still gives each range 2 key tiles.
    #[test]
    fn flash_splits_only_forwards_that_leave_the_card_idle() {
        assert_eq!(flash_kv_splits(34 * 16 * 2, 34, 132), 1);
        assert_eq!(flash_kv_splits(34 * 24, 34, 132), 1);
        assert_eq!(flash_kv_splits(5 * 16, 22, 132), 4);
        assert_eq!(flash_kv_splits(5 * 16 * 2, 22, 132), 1);
        assert_eq!(flash_kv_splits(5 * 16, 3, 132), 1);
        assert_eq!(flash_kv_splits(5 * 16, 5, 132), 2);
        assert_eq!(flash_kv_splits(1, 1000, 132), 16);
        for blocks in 1..200 {
            for tiles in 1..64 {
                let n = flash_kv_splits(blocks, tiles, 132);
                assert!(n == 1 || (blocks < 132 && n * 2 <= tiles && n <= 16), "{blocks} blocks, {tiles} tiles: {n}");
            }
        }
    }

    #[test]
    fn variables_set_switches_and_unset_ones_keep_the_defaults() {
        assert_eq!(KernelConfig::from_vars(|_| None), KernelConfig::default());
        let k = KernelConfig::from_vars(|n| (n == "NF_MULTI_TENSOR").then(|| "0".to_string()));
        assert_eq!(k, KernelConfig { multi_tensor: false, ..Default::default() });
        let k = KernelConfig::from_vars(|n| (n == "NF_FUSED").then(|| "1".to_string()));
        assert_eq!(k, KernelConfig::default());
        // the switches off by default: "0" leaves one off, another value turns it on
        let d = KernelConfig::default();
        assert!(!d.atomic_dq && !d.flash_mt2 && !d.flash_wgmma);
        let k = KernelConfig::from_vars(|n| (n == "NF_ATOMIC_DQ").then(|| "0".to_string()));
        assert_eq!(k, KernelConfig::default());
        let k = KernelConfig::from_vars(|n| (n == "NF_ATOMIC_DQ").then(|| "1".to_string()));
        assert_eq!(k, KernelConfig { atomic_dq: true, ..Default::default() });
        let k = KernelConfig::from_vars(|n| (n == "NF_FLASH_MT2").then(|| "1".to_string()));
        assert_eq!(k, KernelConfig { flash_mt2: true, ..Default::default() });
        let k = KernelConfig::from_vars(|n| (n == "NF_FLASH_WGMMA").then(|| "1".to_string()));
        assert_eq!(k, KernelConfig { flash_wgmma: true, ..Default::default() });
    }

    #[test]
    fn configured_switches_win_and_round_trip() {
        let k = KernelConfig { fused: false, pool_retain: false, ..Default::default() };
        configure(&k);
        assert_eq!(current(), k);
        configure(&KernelConfig::default());
        assert_eq!(current(), KernelConfig::default());
        let text = serde_json::to_string(&k).unwrap();
        assert_eq!(serde_json::from_str::<KernelConfig>(&text).unwrap(), k);
        let e = serde_json::from_str::<KernelConfig>(r#"{"fused": false, "flash": true}"#).unwrap_err().to_string();
        assert!(e.contains("flash"), "{e}");
    }
}
