//! # nf-dataset — latent video clips in Parquet, for Next Forcing
//!
//! The data side of DESIGN §4: the shard format and its writer, a synthetic
//! physics generator in latent space (the quickstart's embedded data), a
//! converter from LingBot-VA `.pth` latents, and the streaming, sharded,
//! resumable reader the worker trains from. `README.md` has the commands.
//!
//! ```no_run
//! use nf_dataset::{DataConfig, Expect, Loader};
//! # fn main() -> Result<(), nf_dataset::DataError> {
//! let cfg = DataConfig { urls: vec!["data/synth".into()], frames: 8, streams: 4, ..Default::default() };
//! let expect = Expect::from_model(&nf_model::ModelConfig::tiny());
//! // rank 1 of 2 serves streams 2..4, 3 samples per stream per step
//! let streams = nf_dataset::rank_streams(4, 2, 1)?;
//! let mut loader = Loader::open(&cfg, &expect, 42, 4, streams, 3, None)?;
//! let b = loader.next_batch()?; // latents (6, 4, 8, H, W)
//! let cursor = loader.cursor(); // save with the checkpoint
//! # Ok(()) }
//! ```
//!
//! The API the trainer uses:
//! - [`DataConfig`] (serde): `urls`, `frames`, `streams` (V; 0 = world size),
//!   `shuffle_buffer`, `prefetch`, `height`/`width` (0 = from the data), `store_options`, `mmap`;
//!   [`DataConfig::num_streams`]`(world)`.
//! - [`Expect`] `{channels, text: Option<(L, D)>, actions: Option<(A, action_dim)>}`,
//!   [`Expect::from_model`]`(&ModelConfig)`.
//! - [`rank_streams`]`(V, world, rank) -> Range<usize>` (errors with the arithmetic when W ∤ V).
//! - [`Loader::open`]`(&cfg, &expect, seed, V, my_streams, per_stream_batch, Option<&DataCursor>)`;
//!   [`Loader::next_batch`]` -> `[`LoadedBatch`]` {batch: nf_model::Batch, clip_ids, fps, origins, wait}`
//!   (blocking); [`Loader::cursor`]` -> `[`DataCursor`]; [`Loader::stats`]` -> `[`DataStats`]
//!   `{rows_ok, bytes_decoded, bytes_fetched, skipped_rows: {reason: n}, skipped_files}`.
//! - [`DataCursor`] `{num_streams, seed, dataset, streams: {v: {epoch, consumed}}}` (serde JSON),
//!   [`DataCursor::merge`] of the ranks' cursors.
//! - [`read_clips`]`(urls, limit) -> Vec<`[`Clip`]`>` whole clips in dataset order, for evaluation.
//! - [`write_synth`]`(dir, &`[`SynthConfig`]`)`: the quickstart data; [`physics`] for rollout checks.
//! - [`SkipReason::ALL`] / [`SkipReason::label`]: the `reason` label values of
//!   `nf_data_skipped_rows_total{reason}`.
//!
//! Modules (the table of contents):
//! - [`schema`]   — the columns, dtypes and schema version; schema checks
//! - [`writer`]   — `ClipRecord` → Parquet shards, row groups cut by bytes
//! - [`store`]    — URLs (path, file, memory, s3, gs, az; dirs, globs) → objects
//! - [`index`]    — footers → sorted (file, row group) units
//! - [`order`]    — epoch shuffle, dealing to virtual streams, row shuffle, crops, cursor (pure)
//! - [`rowgroup`] — fetch + decode one row group (zero-copy blob views)
//! - [`decode`]   — row checks (skip reasons) and bytes → f32 conversion
//! - [`stream`]   — one stream at run time: read-ahead task and sample assembly
//! - [`loader`]   — `DataConfig`, `Loader::open/next_batch/cursor/stats`
//! - [`clips`]    — `read_clips`: whole clips, sequentially, for evaluation
//! - [`sim`]      — a tiny rigid-body world on the latent grid, and its renderer
//! - [`synth`]    — `SynthConfig`, scenarios, `write_synth` (the quickstart data)
//! - [`physics`]  — blob positions from latents, law fits (rollout plausibility)
//! - [`convert`]  — LingBot-VA `.pth` latents → shards
//! - [`inspect`]  — dataset report: shapes, dtypes, bytes, channel stats, invalid rows
//! - [`bench`]    — loader throughput vs raw read speed
//! - [`error`]    — `DataError` (fatal) and `SkipReason` (skipped, counted, logged)

pub mod bench;
pub mod clips;
pub mod convert;
pub mod decode;
pub mod error;
pub mod index;
pub mod inspect;
pub mod loader;
pub mod order;
pub mod physics;
pub mod rowgroup;
pub mod schema;
pub mod sim;
pub mod store;
pub mod stream;
pub mod synth;
pub mod writer;

pub use clips::{read_clips, read_clips_with, Clip};
pub use error::{DataError, Skip, SkipReason};
pub use loader::{DataConfig, DataStats, Expect, LoadedBatch, Loader, SampleOrigin};
pub use order::{rank_streams, DataCursor, StreamCursor};
pub use schema::LatentDtype;
pub use store::{memory_store, StoreOptions};
pub use synth::{write_synth, Scenario, SynthConfig};
pub use writer::{ClipRecord, Compression, ShardWriter, WriterOptions};
