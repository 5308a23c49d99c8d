//! Flash attention against the composite: masked self-attention (training layout) and unmasked cross-attention.
#![allow(unused_imports)] // each section uses part of the shared imports

use super::*;

/// `f` with `kernels.atomic_dq` set to `atomic`, the switches restored after.
pub(super) fn with_atomic_dq<T>(atomic: bool, f: impl FnOnce() -> candle_core::Result<T>) -> candle_core::Result<T> {
    let prev = nf_model::kernels::current();
    nf_model::kernels::configure(&nf_model::kernels::KernelConfig { atomic_dq: atomic, ..prev });
    let out = f();
    nf_model::kernels::configure(&prev);
    out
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

/// The output and dq of `sum(flash(q, k, v) · r)` (deterministic dQ, keys
/// unsplit) with the query tiles `tiles`.
pub(super) fn out_dq(
    (q, k, v): (&Var, &Var, &Var),
    r: &Tensor,
    mask: Option<&FlashMask>,
    tiles: QueryRows,
) -> candle_core::Result<[Tensor; 2]> {
    with_atomic_dq(false, || {
        let out = flash_attention_tiled(q.as_tensor(), k.as_tensor(), v.as_tensor(), mask, KvSplits::Fixed(1), tiles)?;
        let g = (out.to_dtype(DType::F32)? * r)?.sum_all()?.backward()?;
        let dq = g.get(q.as_tensor()).cloned().ok_or_else(|| candle_core::Error::Msg("no gradient".into()))?;
        Ok([out, dq])
    })
}

/// Rows of the 128-query tiles (two 16-row tiles a warp, whatever
/// `kernels.flash_mt2` says; at D = 128 both forwards, 32- and 64-key
/// tiles) with the deterministic dQ: the output and dq against the f32
/// composite's `want`, against the 64-query kernels' (the same formulas;
/// the 32-key forward steps the online softmax more often, so not the same
/// bits), and twice the same bits.
fn tall_rows(
    name: &str,
    qkv: (&Var, &Var, &Var),
    r: &Tensor,
    mask: Option<&FlashMask>,
    want: [&Tensor; 2],
    rows: &mut Vec<Row>,
) -> candle_core::Result<()> {
    let short = out_dq(qkv, r, mask, QueryRows::Short)?;
    let kinds: &[(QueryRows, &str)] = if qkv.0.as_tensor().dim(3)? == 128 {
        &[(QueryRows::Tall, "128-query tiles, 32 keys"), (QueryRows::TallKeys64, "128-query tiles, 64 keys")]
    } else {
        &[(QueryRows::Tall, "128-query tiles")]
    };
    for &(tiles, label) in kinds {
        let (tall, again) = (out_dq(qkv, r, mask, tiles)?, out_dq(qkv, r, mask, tiles)?);
        for (i, what) in ["out", "dq"].into_iter().enumerate() {
            rows.push(Row::untimed(format!("{name}, {label}: {what}"), rel(&tall[i], want[i])?, 2e-2));
            rows.push(Row::untimed(
                format!("{name}, {label}: {what} against 64-query tiles"),
                rel(&tall[i], &short[i])?,
                1e-2,
            ));
        }
        rows.push(Row::untimed(format!("{name}, {label}: twice, max |diff|"), max_abs_diff(&tall, &again)?, 0.0));
    }
    Ok(())
}

/// Flash attention against the composite: masked self-attention (training layout) and unmasked cross-attention.
pub(super) fn rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let bf = DType::BF16;
    let _ = bf;
    // ---- flash attention: masked self-attention (training layout) and unmasked cross-attention
    for (d, heads, frames, hw, apf, m, window) in [
        (16usize, 4usize, 4usize, 16usize, 2usize, 2usize, 64usize),
        (64, 4, 8, 30, 4, 2, 3),
        (128, 2, 5, 24, 0, 1, 64),
    ] {
        let layout = SequenceLayout { frames, video_per_frame: hw, actions_per_frame: apf };
        let l = layout.len();
        let tags = layout.tags(m);
        let codes: Vec<u32> = tags.iter().map(|t| t.code()).collect();
        let tq = Tensor::from_vec(codes.clone(), l, dev)?;
        let mask = FlashMask { q_tags: tq.clone(), k_tags: tq, window };
        let additive = BlockMask::from_tags(&tags, &tags, window).additive(dev)?;
        let b = 2;
        let q = Var::from_tensor(&randn(rng, &[b, l, heads, d], dev, bf)?)?;
        let k = Var::from_tensor(&randn(rng, &[b, l, heads, d], dev, bf)?)?;
        let v = Var::from_tensor(&randn(rng, &[b, l, heads, d], dev, bf)?)?;
        let r = randn(rng, &[b, l, heads, d], dev, DType::F32)?;
        let out = flash_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), Some(&mask))?;
        let g = (out.to_dtype(DType::F32)? * &r)?.sum_all()?.backward()?;
        // reference in f32 from the same bf16 inputs
        let (qf, kf, vf) = (
            q.as_tensor().to_dtype(DType::F32)?,
            k.as_tensor().to_dtype(DType::F32)?,
            v.as_tensor().to_dtype(DType::F32)?,
        );
        let (qv, kv, vv) = (Var::from_tensor(&qf)?, Var::from_tensor(&kf)?, Var::from_tensor(&vf)?);
        let tr = |x: &Tensor| x.transpose(1, 2);
        let reff = ops::attention(&tr(qv.as_tensor())?, &tr(kv.as_tensor())?, &tr(vv.as_tensor())?, Some(&additive))?
            .transpose(1, 2)?;
        let gr = (&reff * &r)?.sum_all()?.backward()?;
        let e_out = rel(&out, &reff)?;
        let e_dq = rel(g.get(q.as_tensor()).unwrap(), gr.get(qv.as_tensor()).unwrap())?;
        let e_dk = rel(g.get(k.as_tensor()).unwrap(), gr.get(kv.as_tensor()).unwrap())?;
        let e_dv = rel(g.get(v.as_tensor()).unwrap(), gr.get(vv.as_tensor()).unwrap())?;
        for (what, e) in [("out", e_out), ("dq", e_dq), ("dk", e_dk), ("dv", e_dv)] {
            rows.push(Row::untimed(format!("flash self-attn D={d} L={l} M={m} w={window}: {what}"), e, 2e-2));
        }
        let name = format!("flash self-attn D={d} L={l} M={m} w={window}, deterministic dQ");
        let want = [gr.get(qv.as_tensor()).unwrap(), gr.get(kv.as_tensor()).unwrap(), gr.get(vv.as_tensor()).unwrap()];
        det_rows(&name, (&q, &k, &v), &r, Some(&mask), want, rows)?;
        let name = format!("flash self-attn D={d} L={l} M={m} w={window}");
        tall_rows(&name, (&q, &k, &v), &r, Some(&mask), [&reff, want[0]], rows)?;
    }
    {
        let (b, lq, lk, h, d) = (2, 150, 77, 4, 64);
        let q = Var::from_tensor(&randn(rng, &[b, lq, h, d], dev, bf)?)?;
        let k = Var::from_tensor(&randn(rng, &[b, lk, h, d], dev, bf)?)?;
        let v = Var::from_tensor(&randn(rng, &[b, lk, h, d], dev, bf)?)?;
        let r = randn(rng, &[b, lq, h, d], dev, DType::F32)?;
        let out = flash_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), None)?;
        let g = (out.to_dtype(DType::F32)? * &r)?.sum_all()?.backward()?;
        let (qv, kv, vv) = (
            Var::from_tensor(&q.as_tensor().to_dtype(DType::F32)?)?,
            Var::from_tensor(&k.as_tensor().to_dtype(DType::F32)?)?,
            Var::from_tensor(&v.as_tensor().to_dtype(DType::F32)?)?,
        );
        let tr = |x: &Tensor| x.transpose(1, 2);
        let reff =
            ops::attention(&tr(qv.as_tensor())?, &tr(kv.as_tensor())?, &tr(vv.as_tensor())?, None)?.transpose(1, 2)?;
        let gr = (&reff * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed("flash cross-attn Lq=150 Lk=77: out", rel(&out, &reff)?, 2e-2));
        for (what, a, r) in [("dq", &q, &qv), ("dk", &k, &kv), ("dv", &v, &vv)] {
            let e = rel(g.get(a.as_tensor()).unwrap(), gr.get(r.as_tensor()).unwrap())?;
            rows.push(Row::untimed(format!("flash cross-attn: {what}"), e, 2e-2));
        }
        let want = [gr.get(qv.as_tensor()).unwrap(), gr.get(kv.as_tensor()).unwrap(), gr.get(vv.as_tensor()).unwrap()];
        det_rows("flash cross-attn, deterministic dQ", (&q, &k, &v), &r, None, want, rows)?;
        tall_rows("flash cross-attn Lq=150 Lk=77", (&q, &k, &v), &r, None, [&reff, want[0]], rows)?;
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
