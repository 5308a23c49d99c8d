//! The trainer's view of its data: this rank's share of the virtual data
//! streams of nf-dataset and the merge of every rank's cursor into one
//! global cursor (the synthetic set a run generates is [`crate::synth`]'s).
//!
//! Streams, not ranks, define the data order: `V` virtual streams each
//! contribute `batch_size / (V / world)` samples per step, and rank r serves
//! streams `r·V/W .. (r+1)·V/W`. So the global batch of a step does not
//! depend on the world size (W must divide V), and a cursor saved at one
//! world size resumes at another.

use nf_dataset::{DataConfig, DataCursor, DataStats, Expect, Loader};
use nf_model::ModelConfig;

use crate::collective::Collective;
use crate::trainer::TrainError;

pub use nf_dataset::synth::SynthConfig;

/// How this rank's loader is cut.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StreamShare {
    pub num_streams: usize,
    pub streams: std::ops::Range<usize>,
    pub per_stream_batch: usize,
}

/// Streams of rank `rank` and samples per stream for `accumulate`
/// micro-batches of `batch_size` samples, or an error with the arithmetic.
/// Micro-batch m of rank r is the share of rank r·k + m of a world W·k
/// without accumulation: its V/(W·k) streams, so both train on the same
/// global batch.
pub fn stream_share(
    num_streams: usize,
    world: usize,
    rank: usize,
    batch_size: usize,
    accumulate: usize,
) -> Result<StreamShare, String> {
    if num_streams == 0 || !num_streams.is_multiple_of(world) {
        return Err(format!(
            "data.streams = {num_streams} virtual streams cannot be split over world size {world} (it must be a positive multiple of it)"
        ));
    }
    let per_rank = num_streams / world;
    if !per_rank.is_multiple_of(accumulate) {
        return Err(format!(
            "data.streams = {num_streams} over world size {world} gives each rank {per_rank} streams, which do not split into \
             parallel.accumulate = {accumulate} micro-batches (each micro-batch reads whole streams): use a multiple of \
             {} streams",
            world * accumulate
        ));
    }
    let per_micro = per_rank / accumulate;
    if !batch_size.is_multiple_of(per_micro) {
        return Err(format!(
            "parallel.batch_size = {batch_size} samples per micro-batch cannot be split over its {per_micro} data streams \
             ({num_streams} streams / world {world} / accumulate {accumulate}); use a multiple of {per_micro}"
        ));
    }
    Ok(StreamShare {
        num_streams,
        streams: rank * per_rank..(rank + 1) * per_rank,
        per_stream_batch: batch_size / per_micro,
    })
}

/// Where this rank's batches come from: its Parquet streams, or one batch
/// in memory served every step (`worker bench` drives the trainer's own
/// step with it).
enum Source {
    Loader(Box<Loader>),
    Fixed(nf_model::Batch),
}

/// One batch as fetched, with the loader state as of it (the trainer may
/// fetch the next batch before the current step is done: the cursor a
/// checkpoint records is the one of the batch the step trained on).
pub struct Fetched {
    pub batch: nf_model::Batch,
    /// Time blocked on the loader (I/O and decode not ready).
    pub loader_wait: std::time::Duration,
    state: Option<(DataCursor, DataStats)>,
}

/// This rank's data.
pub struct RankData {
    source: Source,
    pub share: StreamShare,
    /// Loader state as of the last batch a step consumed.
    consumed: Option<(DataCursor, DataStats)>,
}

impl RankData {
    pub fn open(
        data: &DataConfig,
        model: &ModelConfig,
        seed: u64,
        share: StreamShare,
        cursor: Option<&DataCursor>,
    ) -> Result<Self, TrainError> {
        let loader = Loader::open(
            data,
            &Expect::from_model(model),
            seed,
            share.num_streams,
            share.streams.clone(),
            share.per_stream_batch,
            cursor,
        )
        .map_err(|e| TrainError::Data(e.to_string()))?;
        Ok(Self { source: Source::Loader(Box::new(loader)), share, consumed: None })
    }

    /// `batch` (host tensors) served every step; no cursor to save.
    pub fn fixed(batch: nf_model::Batch) -> Self {
        let share = StreamShare { num_streams: 1, streams: 0..1, per_stream_batch: batch.latents.dims()[0] };
        Self { source: Source::Fixed(batch), share, consumed: None }
    }

    /// The next batch (host tensors).
    pub fn fetch(&mut self) -> Result<Fetched, TrainError> {
        match &mut self.source {
            Source::Loader(l) => {
                let lb = l.next_batch().map_err(|e| TrainError::Data(e.to_string()))?;
                Ok(Fetched { batch: lb.batch, loader_wait: lb.wait, state: Some((l.cursor(), l.stats())) })
            }
            Source::Fixed(b) => Ok(Fetched { batch: b.clone(), loader_wait: Default::default(), state: None }),
        }
    }

    /// Marks `f` as the batch a step trains on.
    pub fn consume(&mut self, f: &mut Fetched) {
        if let Some(s) = f.state.take() {
            self.consumed = Some(s);
        }
    }

    /// Skipped rows by reason, as of the last consumed batch.
    pub fn skipped_rows(&self) -> std::collections::BTreeMap<String, u64> {
        self.consumed.as_ref().map(|(_, s)| s.skipped_rows.clone()).unwrap_or_default()
    }

    /// This rank's cursor: after the last consumed batch (before any, where the loader starts).
    fn cursor(&self) -> Result<DataCursor, TrainError> {
        match (&self.consumed, &self.source) {
            (Some((c, _)), _) => Ok(c.clone()),
            (None, Source::Loader(l)) => Ok(l.cursor()),
            (None, Source::Fixed(_)) => {
                Err(TrainError::Data("an in-memory batch source has no data cursor to checkpoint".into()))
            }
        }
    }

    /// The global cursor: every rank's streams, gathered (collective call).
    pub fn global_cursor(&self, coll: &mut dyn Collective) -> Result<DataCursor, TrainError> {
        let mine = serde_json::to_vec(&self.cursor()?).expect("cursor serialises");
        let all = coll.all_gather_bytes(&mine)?;
        let parts = all
            .iter()
            .enumerate()
            .map(|(r, b)| {
                serde_json::from_slice::<DataCursor>(b)
                    .map_err(|e| TrainError::Data(format!("cursor of rank {r}: {e}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        DataCursor::merge(&parts).map_err(|e| TrainError::Data(e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shares_keep_the_global_batch() {
        let s = stream_share(4, 2, 1, 4, 1).unwrap();
        assert_eq!(s.streams, 2..4);
        assert_eq!(s.per_stream_batch, 2);
        let s1 = stream_share(4, 1, 0, 8, 1).unwrap();
        assert_eq!((s1.streams, s1.per_stream_batch), (0..4, 2));
        let e = stream_share(3, 2, 0, 2, 1).unwrap_err();
        assert!(e.contains("3 virtual streams") && e.contains("world size 2"), "{e}");
        let e = stream_share(4, 2, 0, 3, 1).unwrap_err();
        assert!(e.contains("batch_size = 3") && e.contains("multiple of 2"), "{e}");
    }

    #[test]
    fn accumulation_reads_the_streams_of_the_larger_world() {
        // world 1 × accumulate 2 reads what world 2 reads, per stream alike
        let acc = stream_share(4, 1, 0, 2, 2).unwrap();
        let w2: Vec<_> = (0..2).map(|r| stream_share(4, 2, r, 2, 1).unwrap()).collect();
        assert_eq!(acc.streams, w2[0].streams.start..w2[1].streams.end);
        assert_eq!(acc.per_stream_batch, w2[0].per_stream_batch);
        let e = stream_share(2, 1, 0, 2, 4).unwrap_err();
        assert!(e.contains("accumulate = 4") && e.contains("multiple of 4 streams"), "{e}");
        let e = stream_share(4, 1, 0, 3, 2).unwrap_err();
        assert!(e.contains("batch_size = 3") && e.contains("accumulate 2"), "{e}");
    }
}
