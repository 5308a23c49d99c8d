//! Flash attention against the composite: masked self-attention (training layout) and unmasked cross-attention.
#![allow(unused_imports)] // each section uses part of the shared imports

use super::*;

/// `f` with the kernel switches as `set` changes them, restored after.
fn with_switches<T>(
    set: impl FnOnce(&mut nf_model::kernels::KernelConfig),
    f: impl FnOnce() -> candle_core::Result<T>,
) -> candle_core::Result<T> {
    let prev = nf_model::kernels::current();
    let mut k = prev;
    set(&mut k);
    nf_model::kernels::configure(&k);
    let out = f();
    nf_model::kernels::configure(&prev);
    out
}

/// `f` with `kernels.atomic_dq` set to `atomic`, the switches restored after.
pub(super) fn with_atomic_dq<T>(atomic: bool, f: impl FnOnce() -> candle_core::Result<T>) -> candle_core::Result<T> {
    with_switches(|k| k.atomic_dq = atomic, f)
}

/// `f` with `kernels.flash_wgmma` set to `on`, the switches restored after.
pub(super) fn with_wgmma<T>(on: bool, f: impl FnOnce() -> candle_core::Result<T>) -> candle_core::Result<T> {
    with_switches(|k| k.flash_wgmma = on, f)
}

/// `f` with `kernels.flash_k32` set to `on`, the switches restored after.
pub(super) fn with_k32<T>(on: bool, f: impl FnOnce() -> candle_core::Result<T>) -> candle_core::Result<T> {
    with_switches(|k| k.flash_k32 = on, f)
}

/// dq, dk, dv of `sum(flash(q, k, v) · r)`.
fn grads3(q: &Var, k: &Var, v: &Var, r: &Tensor, mask: Option<&FlashMask>) -> candle_core::Result<[Tensor; 3]> {
    let out = flash_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), mask)?;
    let g = (out.to_dtype(DType::F32)? * r)?.sum_all()?.backward()?;
    let get = |x: &Var| g.get(x.as_tensor()).cloned().ok_or_else(|| candle_core::Error::Msg("no gradient".into()));
    Ok([get(q)?, get(k)?, get(v)?])
}

/// The largest |a − b| over pairs of tensors of the same shapes (0: the same values).
fn max_abs_diff(a: &[Tensor], b: &[Tensor]) -> candle_core::Result<f64> {
    let mut diff = 0f64;
    for (a, b) in a.iter().zip(b) {
        let d = (a.to_dtype(DType::F64)? - b.to_dtype(DType::F64)?)?.abs()?.max_all()?;
        diff = diff.max(d.to_scalar::<f64>()?);
    }
    Ok(diff)
}

/// Rows of the deterministic backward (kernels.atomic_dq off) of
/// `sum(flash(q, k, v) · r)`, run twice: each gradient against the f32
/// composite's `want`, and the second run's bits against the first's.
fn det_rows(
    name: &str,
    (q, k, v): (&Var, &Var, &Var),
    r: &Tensor,
    mask: Option<&FlashMask>,
    want: [&Tensor; 3],
    rows: &mut Vec<Row>,
) -> candle_core::Result<()> {
    let run = || with_atomic_dq(false, || grads3(q, k, v, r, mask));
    let (first, second) = (run()?, run()?);
    for (i, what) in ["dq", "dk", "dv"].into_iter().enumerate() {
        rows.push(Row::untimed(format!("{name}: {what}"), rel(&first[i], want[i])?, 2e-2));
    }
    rows.push(Row::untimed(format!("{name}: twice, max |diff|"), max_abs_diff(&first, &second)?, 0.0));
    Ok(())
}

/// The output, dq, dk and dv of `sum(flash(q, k, v) · r)` (deterministic
/// dQ, keys unsplit) with the query tiles `tiles`.
fn out_grads(
    (q, k, v): (&Var, &Var, &Var),
    r: &Tensor,
    mask: Option<&FlashMask>,
    tiles: QueryRows,
) -> candle_core::Result<[Tensor; 4]> {
    with_atomic_dq(false, || {
        let out = flash_attention_tiled(q.as_tensor(), k.as_tensor(), v.as_tensor(), mask, KvSplits::Fixed(1), tiles)?;
        let g = (out.to_dtype(DType::F32)? * r)?.sum_all()?.backward()?;
        let get = |x: &Var| g.get(x.as_tensor()).cloned().ok_or_else(|| candle_core::Error::Msg("no gradient".into()));
        Ok([out, get(q)?, get(k)?, get(v)?])
    })
}

/// Rows of other kernels than the defaults on case `c`, named `label`:
/// their results `got` (out, dq, dk, dv; the first `n` of them) against the
/// f32 composite's and against the default kernels' `base` (named `base_of`),
/// and a second run `again` against `got`, bit for bit.
fn variant_rows(
    c: &Case,
    label: &str,
    n: usize,
    [got, again, base]: [&[Tensor; 4]; 3],
    base_of: &str,
    rows: &mut Vec<Row>,
) -> candle_core::Result<()> {
    let want = [&c.want_out, &c.want[0], &c.want[1], &c.want[2]];
    for (i, what) in ["out", "dq", "dk", "dv"].into_iter().enumerate().take(n) {
        rows.push(Row::untimed(format!("{}, {label}: {what}", c.name), rel(&got[i], want[i])?, 2e-2));
        rows.push(Row::untimed(
            format!("{}, {label}: {what} against {base_of}", c.name),
            rel(&got[i], &base[i])?,
            1e-2,
        ));
    }
    rows.push(Row::untimed(format!("{}, {label}: twice, max |diff|", c.name), max_abs_diff(got, again)?, 0.0));
    Ok(())
}

/// Rows of the 128-query tiles (two 16-row tiles a warp, whatever
/// `kernels.flash_mt2` says; at D = 128 both forwards, 32- and 64-key
/// tiles) with the deterministic dQ on case `c`: the output and dq against
/// the f32 composite's, against the 64-query kernels' (the same formulas;
/// the 32-key forward steps the online softmax more often, so not the same
/// bits), and twice the same bits.
fn tall_rows(c: &Case, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let (qkv, mask) = (c.qkv(), c.mask.as_ref());
    let short = out_grads(qkv, &c.r, mask, QueryRows::Short)?;
    let kinds: &[(QueryRows, &str)] = if c.q.as_tensor().dim(3)? == 128 {
        &[(QueryRows::Tall, "128-query tiles, 32 keys"), (QueryRows::TallKeys64, "128-query tiles, 64 keys")]
    } else {
        &[(QueryRows::Tall, "128-query tiles")]
    };
    for &(tiles, label) in kinds {
        let (tall, again) = (out_grads(qkv, &c.r, mask, tiles)?, out_grads(qkv, &c.r, mask, tiles)?);
        variant_rows(c, label, 2, [&tall, &again, &short], "64-query tiles", rows)?;
    }
    Ok(())
}

/// Rows of the wgmma kernels (`kernels.flash_wgmma`: the forward, the
/// dK/dV and the dQ kernels, 64-query tiles, D = 64 and 128) on case `c`:
/// the output, dq, dk and dv against the f32 composite's and against the
/// mma.sync kernels' (the same formulas and order of sums, so within
/// rounding of the products), and twice the same bits.
fn wgmma_rows(c: &Case, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    if ![64, 128].contains(&c.q.as_tensor().dim(3)?) {
        return Ok(());
    }
    let (qkv, mask) = (c.qkv(), c.mask.as_ref());
    let run = |on| with_wgmma(on, || out_grads(qkv, &c.r, mask, QueryRows::Short));
    let (mma, wg, again) = (run(false)?, run(true)?, run(true)?);
    variant_rows(c, "wgmma", 4, [&wg, &again, &mma], "mma.sync", rows)
}

/// Rows of the 32-key forward and dQ kernels (`kernels.flash_k32`, D = 128,
/// 64-query tiles) on case `c`: the output and dq, dk, dv against the f32
/// composite's and against the 64-key kernels' (the same formulas, the sums
/// over keys in other groupings), and twice the same bits.
fn k32_rows(c: &Case, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    if c.q.as_tensor().dim(3)? != 128 {
        return Ok(());
    }
    let (qkv, mask) = (c.qkv(), c.mask.as_ref());
    let run = |on| with_k32(on, || out_grads(qkv, &c.r, mask, QueryRows::Short));
    let (k64, k32, again) = (run(false)?, run(true)?, run(true)?);
    variant_rows(c, "32-key tiles", 4, [&k32, &again, &k64], "64-key tiles", rows)
}

/// A section of its own at the end of the report for kernels not yet run
/// on a GPU, so that a fault in them does not cost the rows before them:
/// `case_rows` on the cases of [`rows`] (drawn again), then `timings`.
fn variant_section(
    rng: &mut Rng,
    dev: &Device,
    rows: &mut Vec<Row>,
    case_rows: fn(&Case, &mut Vec<Row>) -> candle_core::Result<()>,
    timings: fn(&mut Rng, &Device, &mut Vec<Row>) -> candle_core::Result<()>,
) -> candle_core::Result<()> {
    for shape in SELF_CASES {
        case_rows(&Case::self_attn(rng, dev, shape)?, rows)?;
    }
    case_rows(&Case::cross_attn(rng, dev)?, rows)?;
    timings(rng, dev, rows)
}

/// The 128-query flash tiles (`kernels.flash_mt2`) against the composite
/// and the 64-query kernels, then timed ([`variant_section`]).
pub(super) fn tall_section(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    variant_section(rng, dev, rows, tall_rows, super::timings::tall_rows)
}

/// The wgmma flash kernels (`kernels.flash_wgmma`, sm_90a) against the
/// composite and the mma.sync kernels at D = 64 and 128, then timed
/// ([`variant_section`]).
pub(super) fn wgmma_section(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    variant_section(rng, dev, rows, wgmma_rows, super::timings::wgmma_rows)
}

/// The 32-key forward and dQ kernels at D = 128 (`kernels.flash_k32`)
/// against the composite and the 64-key kernels, then timed
/// ([`variant_section`]).
pub(super) fn k32_section(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    variant_section(rng, dev, rows, k32_rows, super::timings::k32_rows)
}

/// An attention case: bf16 inputs, the output's weights `r` of the loss
/// `sum(out · r)`, the mask, and the f32 composite's output and dq, dk, dv
/// from the same inputs.
struct Case {
    name: String,
    q: Var,
    k: Var,
    v: Var,
    r: Tensor,
    mask: Option<FlashMask>,
    want_out: Tensor,
    want: [Tensor; 3],
}

impl Case {
    /// Masked self-attention in the training layout: `frames` frames of `hw`
    /// video and `apf` action tokens, chunks of `m` frames, `window` blocks.
    fn self_attn(
        rng: &mut Rng,
        dev: &Device,
        (d, heads, frames, hw, apf, m, window): (usize, usize, usize, usize, usize, usize, usize),
    ) -> candle_core::Result<Self> {
        let layout = SequenceLayout { frames, video_per_frame: hw, actions_per_frame: apf };
        let l = layout.len();
        let tags = layout.tags(m);
        let codes: Vec<u32> = tags.iter().map(|t| t.code()).collect();
        let tq = Tensor::from_vec(codes, l, dev)?;
        let mask = FlashMask { q_tags: tq.clone(), k_tags: tq, window };
        let additive = BlockMask::from_tags(&tags, &tags, window).additive(dev)?;
        let name = format!("flash self-attn D={d} L={l} M={m} w={window}");
        Self::new(name, rng, dev, (2, l, l, heads, d), Some(mask), Some(&additive))
    }

    /// Unmasked cross-attention of 150 queries against 77 keys.
    fn cross_attn(rng: &mut Rng, dev: &Device) -> candle_core::Result<Self> {
        Self::new("flash cross-attn Lq=150 Lk=77".into(), rng, dev, (2, 150, 77, 4, 64), None, None)
    }

    fn new(
        name: String,
        rng: &mut Rng,
        dev: &Device,
        (b, lq, lk, h, d): (usize, usize, usize, usize, usize),
        mask: Option<FlashMask>,
        additive: Option<&Tensor>,
    ) -> candle_core::Result<Self> {
        let bf = DType::BF16;
        let q = Var::from_tensor(&randn(rng, &[b, lq, h, d], dev, bf)?)?;
        let k = Var::from_tensor(&randn(rng, &[b, lk, h, d], dev, bf)?)?;
        let v = Var::from_tensor(&randn(rng, &[b, lk, h, d], dev, bf)?)?;
        let r = randn(rng, &[b, lq, h, d], dev, DType::F32)?;
        // reference in f32 from the same bf16 inputs
        let f32var = |x: &Var| Var::from_tensor(&x.as_tensor().to_dtype(DType::F32)?);
        let (qv, kv, vv) = (f32var(&q)?, f32var(&k)?, f32var(&v)?);
        let tr = |x: &Tensor| x.transpose(1, 2);
        let want_out = ops::attention(&tr(qv.as_tensor())?, &tr(kv.as_tensor())?, &tr(vv.as_tensor())?, additive)?
            .transpose(1, 2)?;
        let gr = (&want_out * &r)?.sum_all()?.backward()?;
        let get = |x: &Var| gr.get(x.as_tensor()).cloned().ok_or_else(|| candle_core::Error::Msg("no gradient".into()));
        let want = [get(&qv)?, get(&kv)?, get(&vv)?];
        Ok(Self { name, q, k, v, r, mask, want_out, want })
    }

    fn qkv(&self) -> (&Var, &Var, &Var) {
        (&self.q, &self.k, &self.v)
    }
}

/// The self-attention cases: head widths 16, 64 (window 3) and 128 (M = 1).
const SELF_CASES: [(usize, usize, usize, usize, usize, usize, usize); 3] =
    [(16, 4, 4, 16, 2, 2, 64), (64, 4, 8, 30, 4, 2, 3), (128, 2, 5, 24, 0, 1, 64)];

/// Flash attention against the composite: masked self-attention (training layout) and unmasked cross-attention.
pub(super) fn rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let bf = DType::BF16;
    // ---- flash attention: masked self-attention (training layout) and unmasked cross-attention
    let mut cases = vec![];
    for shape in SELF_CASES {
        cases.push(Case::self_attn(rng, dev, shape)?);
    }
    cases.push(Case::cross_attn(rng, dev)?);
    for c in &cases {
        let [q, k, v] = [&c.q, &c.k, &c.v].map(Var::as_tensor);
        let out = flash_attention(q, k, v, c.mask.as_ref())?;
        let g = (out.to_dtype(DType::F32)? * &c.r)?.sum_all()?.backward()?;
        rows.push(Row::untimed(format!("{}: out", c.name), rel(&out, &c.want_out)?, 2e-2));
        for (i, (what, x)) in [("dq", q), ("dk", k), ("dv", v)].into_iter().enumerate() {
            let got = g.get(x).ok_or_else(|| candle_core::Error::Msg(format!("{}: no {what}", c.name)))?;
            rows.push(Row::untimed(format!("{}: {what}", c.name), rel(got, &c.want[i])?, 2e-2));
        }
        let want = [&c.want[0], &c.want[1], &c.want[2]];
        det_rows(&format!("{}, deterministic dQ", c.name), c.qkv(), &c.r, c.mask.as_ref(), want, rows)?;
    }
    // a generation pass: the last chunk's noisy queries against every key of
    // the sequence, where the forward splits the keys (split-KV); forced
    // splits of 1 (unsplit), 3 and the shape's own choice, against the composite
    {
        let layout = SequenceLayout { frames: 16, video_per_frame: 60, actions_per_frame: 4 };
        let tags = layout.tags(2);
        let qtags = last_chunk_queries(&layout, 2);
        let (lq, lk) = (qtags.len(), tags.len());
        let code = |t: &[nf_model::mask::TokenTag]| -> Vec<u32> { t.iter().map(|t| t.code()).collect() };
        let mask = FlashMask {
            q_tags: Tensor::from_vec(code(&qtags), lq, dev)?,
            k_tags: Tensor::from_vec(code(&tags), lk, dev)?,
            window: 64,
        };
        let additive = BlockMask::from_tags(&qtags, &tags, 64).additive(dev)?;
        let (b, h, d) = (1, 4, 64);
        let q = randn(rng, &[b, lq, h, d], dev, bf)?;
        let k = randn(rng, &[b, lk, h, d], dev, bf)?;
        let v = randn(rng, &[b, lk, h, d], dev, bf)?;
        let tr = |x: &Tensor| x.to_dtype(DType::F32)?.transpose(1, 2);
        let reff = ops::attention(&tr(&q)?, &tr(&k)?, &tr(&v)?, Some(&additive))?.transpose(1, 2)?;
        for splits in [KvSplits::Fixed(1), KvSplits::Fixed(3), KvSplits::ByShape] {
            let out = flash_attention_split(&q, &k, &v, Some(&mask), splits)?;
            let name = match splits {
                KvSplits::Fixed(n) => n.to_string(),
                _ => "by shape".to_string(),
            };
            rows.push(Row::untimed(
                format!("flash cached attn Lq={lq} Lk={lk} splits {name}: out"),
                rel(&out, &reff)?,
                2e-2,
            ));
        }
    }

    Ok(())
}
