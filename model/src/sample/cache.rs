//! The KV cache of a rollout: each block's keys/values of the committed
//! clean tokens, their tags, and the window's eviction.

use candle_core::{Device, Result as CResult, Tensor};

use crate::layers::KeyValue;
use crate::mask::{AttnMask, TokenTag};

/// Keys/values of cached clean tokens, one entry per block, and their tags.
#[derive(Clone, Debug, Default)]
pub(super) struct Cache {
    pub(super) kv: Vec<KeyValue>,
    pub(super) tags: Vec<TokenTag>,
}

impl Cache {
    pub(super) fn past(&self) -> Option<&[KeyValue]> {
        (!self.tags.is_empty()).then_some(self.kv.as_slice())
    }

    /// The mask of new tokens `tags` over `[cache ; themselves]`.
    pub(super) fn mask(&self, tags: &[TokenTag], window: usize, dev: &Device) -> AttnMask {
        let keys: Vec<TokenTag> = self.tags.iter().chain(tags).copied().collect();
        AttnMask::new(tags.to_vec(), keys, window, dev)
    }

    /// Appends new keys/values, detached: the parameters are `Var`s, so
    /// every output records its graph, and a cache holding that graph would
    /// keep every intermediate of every pass alive.
    pub(super) fn append(&mut self, kv: Vec<KeyValue>, tags: Vec<TokenTag>) -> CResult<()> {
        let kv: Vec<KeyValue> = kv.iter().map(KeyValue::detach).collect();
        if self.tags.is_empty() {
            self.kv = kv;
        } else {
            self.kv = self.kv.iter().zip(&kv).map(|(a, b)| KeyValue::cat(&[a, b])).collect::<CResult<_>>()?;
        }
        self.tags.extend(tags);
        Ok(())
    }

    /// Drops tokens no future query can see: every later query has block
    /// ≥ `min_query_block`, and the window hides keys more than `window` below it.
    pub(super) fn evict(&mut self, min_query_block: i64, window: usize) -> CResult<()> {
        let keep: Vec<u32> = (0..self.tags.len() as u32)
            .filter(|&j| min_query_block - self.tags[j as usize].block <= window as i64)
            .collect();
        if keep.len() == self.tags.len() {
            return Ok(());
        }
        let dev = self.kv[0].k.device().clone();
        let idx = Tensor::new(keep.as_slice(), &dev)?;
        self.kv = self.kv.iter().map(|kv| kv.select(&idx)).collect::<CResult<_>>()?;
        self.tags = keep.iter().map(|&j| self.tags[j as usize]).collect();
        Ok(())
    }

    pub(super) fn bytes(&self) -> usize {
        self.kv.iter().map(KeyValue::bytes).sum()
    }
}
