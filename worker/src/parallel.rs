//! Parallelism as a validated value: world, rank, sharding mode, and the
//! layout of the flat parameter space in gradient buckets and shards.
//!
//! The flat space holds every parameter in reverse execution order
//! ([`crate::order`]: the order the backward makes their gradients final,
//! derived from the names, identical on every rank), so bucket 0 is final
//! first and each bucket about when its own gradients are. It is cut into
//! buckets of at most `bucket_elems` values; each bucket travels as one
//! collective. With `shard = "optimizer"` each
//! bucket is padded to a multiple of the world size and rank r owns chunk r
//! of every bucket (ZeRO-1): reduce-scatter gradients, AdamW on the owned
//! chunks, all-gather parameters.
//!
//! With `shard = "full"` (ZeRO-3, [`crate::fsdp`]) the buckets are the
//! shard units instead ([`FlatLayout::from_units`]): each transformer block
//! (main and MCP) is one, and each run of the other parameters between
//! blocks in the flat order is one; rank r holds chunk r of every unit —
//! of the parameters, the gradients and the optimizer state — and nothing
//! else between steps.

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// How optimizer state is distributed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShardMode {
    /// Every rank holds the full fp32 master weights and moments.
    #[default]
    None,
    /// Each rank holds 1/world of them (reduce-scatter → local AdamW → all-gather).
    Optimizer,
    /// Each rank holds 1/world of the parameters, gradients and optimizer
    /// state (ZeRO-3, FSDP2's `fully_shard` per block): a block's
    /// parameters are all-gathered for its forward and again for its
    /// backward, and its gradients reduce-scattered as soon as they are
    /// final ([`crate::fsdp`]).
    Full,
}

impl ShardMode {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            ShardMode::None => "none",
            ShardMode::Optimizer => "optimizer",
            ShardMode::Full => "full",
        }
    }

    /// Whether each rank keeps only its chunk of the optimizer state (and
    /// writes its own optimizer file).
    pub fn sharded(self) -> bool {
        self != ShardMode::None
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum ParallelError {
    #[error("rank {rank} is not below world size {world}")]
    RankOutOfRange { rank: usize, world: usize },
    #[error("world size must be at least 1")]
    EmptyWorld,
    #[error("gradient bucket size must hold at least one value per rank (bucket_elems {bucket} < world {world})")]
    BucketTooSmall { bucket: usize, world: usize },
}

/// Who this rank is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Parallelism {
    pub rank: usize,
    pub world: usize,
    /// Rank within its host (GPU index).
    pub local_rank: usize,
    pub shard: ShardMode,
}

impl Parallelism {
    pub fn new(rank: usize, world: usize, local_rank: usize, shard: ShardMode) -> Result<Self, ParallelError> {
        if world == 0 {
            return Err(ParallelError::EmptyWorld);
        }
        if rank >= world {
            return Err(ParallelError::RankOutOfRange { rank, world });
        }
        Ok(Self { rank, world, local_rank, shard })
    }

    pub fn is_primary(&self) -> bool {
        self.rank == 0
    }
}

/// One bucket: `len` parameters starting at `start` of the flat space,
/// padded to `padded` values on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Bucket {
    pub start: usize,
    pub len: usize,
    pub padded: usize,
}

/// Buckets of the flat space and this rank's shard of them.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FlatLayout {
    /// Total parameters N.
    pub numel: usize,
    pub world: usize,
    /// Largest bucket (values).
    pub bucket_elems: usize,
    pub buckets: Vec<Bucket>,
}

impl FlatLayout {
    /// Cuts `numel` values into buckets of at most `bucket_elems`, each padded
    /// to a multiple of `world` (padding is only used when sharding).
    pub fn new(numel: usize, bucket_elems: usize, world: usize) -> Result<Self, ParallelError> {
        if world == 0 {
            return Err(ParallelError::EmptyWorld);
        }
        if bucket_elems < world {
            return Err(ParallelError::BucketTooSmall { bucket: bucket_elems, world });
        }
        let mut buckets = vec![];
        let mut start = 0;
        while start < numel {
            let len = bucket_elems.min(numel - start);
            buckets.push(Bucket { start, len, padded: len.div_ceil(world) * world });
            start += len;
        }
        Ok(Self { numel, world, bucket_elems, buckets })
    }

    /// One bucket per unit of `lens` values, in order (`shard = "full"`:
    /// the units of [`crate::fsdp::Units`]), each padded to a multiple of
    /// `world`; `bucket_elems` is the largest unit.
    pub fn from_units(lens: &[usize], world: usize) -> Result<Self, ParallelError> {
        if world == 0 {
            return Err(ParallelError::EmptyWorld);
        }
        let mut buckets = Vec::with_capacity(lens.len());
        let mut start = 0;
        for &len in lens.iter().filter(|&&l| l > 0) {
            buckets.push(Bucket { start, len, padded: len.div_ceil(world) * world });
            start += len;
        }
        let bucket_elems = lens.iter().copied().max().unwrap_or(0).max(world);
        Ok(Self { numel: start, world, bucket_elems, buckets })
    }

    /// The bucket holding flat position `pos` (`pos < numel`).
    pub fn bucket_of(&self, pos: usize) -> usize {
        self.buckets.partition_point(|b| b.start + b.len <= pos)
    }

    /// Values per rank in bucket b when sharded.
    pub fn chunk(&self, b: usize) -> usize {
        self.buckets[b].padded / self.world
    }

    /// Total values rank r owns when sharded (including padding).
    pub fn shard_len(&self) -> usize {
        (0..self.buckets.len()).map(|b| self.chunk(b)).sum()
    }

    /// For rank `r`, the flat-space ranges it owns: `(shard offset, flat start, len)`
    /// of the real (non-padding) values, bucket by bucket.
    pub fn owned_ranges(&self, r: usize) -> Vec<(usize, usize, usize)> {
        let mut out = vec![];
        let mut off = 0;
        for (b, bk) in self.buckets.iter().enumerate() {
            let k = self.chunk(b);
            let lo = r * k;
            let hi = ((r + 1) * k).min(bk.len);
            if hi > lo {
                out.push((off, bk.start + lo, hi - lo));
            }
            off += k;
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buckets_cover_the_space_and_shards_partition_it() {
        for (n, be, w) in [(10, 4, 3), (1000, 128, 4), (7, 100, 2), (12, 3, 3)] {
            let l = FlatLayout::new(n, be, w).unwrap();
            assert_eq!(l.buckets.iter().map(|b| b.len).sum::<usize>(), n);
            assert!(l.buckets.iter().all(|b| b.padded % w == 0 && b.padded >= b.len && b.padded - b.len < w));
            let mut covered = vec![0u8; n];
            for r in 0..w {
                for (_, s, len) in l.owned_ranges(r) {
                    for c in &mut covered[s..s + len] {
                        *c += 1;
                    }
                }
            }
            assert!(covered.iter().all(|&c| c == 1), "n={n} be={be} w={w}: {covered:?}");
        }
    }

    #[test]
    fn unit_layouts_pad_each_unit_and_find_positions() {
        let l = FlatLayout::from_units(&[5, 3, 8], 4).unwrap();
        assert_eq!(l.numel, 16);
        assert_eq!(
            l.buckets.iter().map(|b| (b.start, b.len, b.padded)).collect::<Vec<_>>(),
            [(0, 5, 8), (5, 3, 4), (8, 8, 8)]
        );
        assert_eq!(l.shard_len(), 2 + 1 + 2);
        assert_eq!([0, 4, 5, 7, 8, 15].map(|p| l.bucket_of(p)), [0, 0, 1, 1, 2, 2]);
        // uniform buckets agree with their arithmetic
        let u = FlatLayout::new(1000, 128, 4).unwrap();
        assert!((0..1000).all(|p| u.bucket_of(p) == p / 128));
    }

    #[test]
    fn errors_show_the_numbers() {
        assert_eq!(
            Parallelism::new(2, 2, 0, ShardMode::None).unwrap_err().to_string(),
            "rank 2 is not below world size 2"
        );
        let e = FlatLayout::new(10, 2, 4).unwrap_err().to_string();
        assert!(e.contains("bucket_elems 2") && e.contains("world 4"), "{e}");
    }
}
