//! The KV cache of a rollout: each block's keys/values of the committed
//! clean tokens, their tags, and the window's eviction.

use candle_core::{Device, Result as CResult, Tensor};

use crate::layers::KeyValue;
use crate::mask::{AttnMask, TokenTag};

/// Keys/values of cached clean tokens, one entry per block, and their tags;
/// while a trajectory's passes read it, a staged copy with room for their
/// tokens.
#[derive(Clone, Debug, Default)]
pub(super) struct Cache {
    pub(super) kv: Vec<KeyValue>,
    pub(super) tags: Vec<TokenTag>,
    /// Each block's cache staged for passes of n tokens (`KeyValue::staged`),
    /// made at the first such pass after the cache changed.
    staged: Option<(usize, Vec<KeyValue>)>,
}

impl Cache {
    /// The cache as a commit reads it (its own tokens concatenated after).
    pub(super) fn past(&self) -> Option<&[KeyValue]> {
        (!self.tags.is_empty()).then_some(self.kv.as_slice())
    }

    /// The cache as a denoising pass of `n` tokens reads it: staged once
    /// per trajectory (the cache is the same in every pass of one), so each
    /// pass writes its `n` keys/values into the slot instead of copying the
    /// whole cache again. A CUDA graph recorded over a pass reads the staged
    /// buffers, which stay until the next commit changes the cache. The
    /// cache itself then becomes a view of their front, so the staged copy
    /// is the only one held.
    pub(super) fn past_for(&mut self, n: usize) -> CResult<Option<&[KeyValue]>> {
        if self.tags.is_empty() {
            return Ok(None);
        }
        if self.staged.as_ref().is_none_or(|(m, _)| *m != n) {
            self.staged = None;
            let staged = self.kv.iter().map(|kv| kv.staged(n)).collect::<CResult<Vec<_>>>()?;
            self.kv = staged.iter().map(KeyValue::front).collect::<CResult<_>>()?;
            self.staged = Some((n, staged));
        }
        Ok(self.staged.as_ref().map(|(_, kv)| kv.as_slice()))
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
        self.staged = None;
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
        self.staged = None;
        let dev = self.kv[0].k.device().clone();
        let idx = Tensor::new(keep.as_slice(), &dev)?;
        self.kv = self.kv.iter().map(|kv| kv.select(&idx)).collect::<CResult<_>>()?;
        self.tags = keep.iter().map(|&j| self.tags[j as usize]).collect();
        Ok(())
    }

    /// Bytes held: the staged buffers while there are (the cache is a view
    /// of them), else the cache.
    pub(super) fn bytes(&self) -> usize {
        let kv = self.staged.as_ref().map_or(&self.kv, |(_, kv)| kv);
        kv.iter().map(KeyValue::bytes).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A trajectory's passes read one staged copy of the cache (made at the
    /// first, the same tensor after), with zeros where each pass writes its
    /// own tokens; a commit drops it, and the next trajectory stages again.
    #[test]
    fn a_trajectory_stages_the_cache_once_and_a_commit_drops_it() {
        let dev = Device::Cpu;
        let kv = |v: &[f32]| {
            let t = Tensor::new(v, &dev).unwrap().reshape((1, v.len(), 1, 1)).unwrap();
            KeyValue::new(t.clone(), t)
        };
        let tags = |blocks: &[i64]| blocks.iter().map(|&b| TokenTag { block: b, noisy: false }).collect::<Vec<_>>();
        let mut c = Cache::default();
        assert!(c.past_for(2).unwrap().is_none(), "an empty cache stages nothing");
        c.append(vec![kv(&[1.0, 2.0, 3.0])], tags(&[0, 0, 0])).unwrap();
        let plain = c.bytes();
        let first = c.past_for(2).unwrap().unwrap()[0].clone();
        assert_eq!(first.k.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![1.0, 2.0, 3.0, 0.0, 0.0]);
        assert_eq!(c.past_for(2).unwrap().unwrap()[0].k.id(), first.k.id(), "the second pass restaged");
        assert_eq!(c.bytes(), first.bytes(), "the staged buffers are what the cache holds");
        assert_eq!(
            c.kv[0].k.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![1.0, 2.0, 3.0],
            "a view of their front"
        );
        // a pass writes its keys into the slot: the same values as concatenating
        let all = first.with(&kv(&[7.0, 8.0])).unwrap();
        assert_eq!(all.k.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![1.0, 2.0, 3.0, 7.0, 8.0]);
        assert!(first.with(&kv(&[7.0])).is_err(), "a pass of another size");
        assert_eq!(
            c.kv[0].k.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            vec![1.0, 2.0, 3.0],
            "the slot write left the cache"
        );
        c.append(vec![kv(&[4.0])], tags(&[1])).unwrap();
        assert_eq!(c.bytes(), plain + 8, "the commit dropped the staged copy (one token more of k and v, f32)");
        let next = c.past_for(2).unwrap().unwrap()[0].clone();
        assert_ne!(next.k.id(), first.k.id());
        assert_eq!(next.k.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![1.0, 2.0, 3.0, 4.0, 0.0, 0.0]);
    }

    #[test]
    fn eviction_keeps_what_the_window_shows() {
        let dev = Device::Cpu;
        let tags: Vec<TokenTag> = [0, 1, 2, 3, 4, 5].iter().map(|&b| TokenTag { block: b, noisy: false }).collect();
        let k = Tensor::arange(0f32, 6.0, &dev).unwrap().reshape((1, 1, 6, 1)).unwrap();
        let k = k.transpose(1, 2).unwrap(); // (B, L, H, Dh)
        let mut c = Cache::default();
        c.append(vec![KeyValue::new(k.clone(), k)], tags).unwrap();
        c.evict(6, 3).unwrap(); // queries at block ≥ 6 see blocks ≥ 3
        assert_eq!(c.tags.iter().map(|t| t.block).collect::<Vec<_>>(), vec![3, 4, 5]);
        assert_eq!(c.kv[0].k.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![3.0, 4.0, 5.0]);
    }
}
