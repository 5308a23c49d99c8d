//! Timings at the small preset's shapes (B = 2, L = 2176, D = 1024, H = 16; fwd+bwd), fused against composite.
#![allow(unused_imports)] // each section uses part of the shared imports

use super::optim::CompositeAdamW;
use super::*;

/// Timings at the small preset's shapes (B = 2, L = 2176, D = 1024, H = 16; fwd+bwd), fused against composite.
pub(super) fn rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let bf = DType::BF16;
    let _ = bf;
    // ---- timings at the small preset's shapes: B=2, L=2176, D=1024, H=16 (fwd+bwd)
    let (b, fr, hw, apf, dmod, h) = (2usize, 8usize, 120usize, 16usize, 1024usize, 16usize);
    let layout = SequenceLayout { frames: fr, video_per_frame: hw, actions_per_frame: apf };
    let l = layout.len();
    let tags = layout.tags(2);
    let codes: Vec<u32> = tags.iter().map(|t| t.code()).collect();
    let tq = Tensor::from_vec(codes, l, dev)?;
    let fmask = FlashMask { q_tags: tq.clone(), k_tags: tq, window: 64 };
    let additive = BlockMask::from_tags(&tags, &tags, 64).additive(dev)?;
    let q = Var::from_tensor(&randn(rng, &[b, l, h, dmod / h], dev, bf)?)?;
    let k = Var::from_tensor(&randn(rng, &[b, l, h, dmod / h], dev, bf)?)?;
    let v = Var::from_tensor(&randn(rng, &[b, l, h, dmod / h], dev, bf)?)?;
    let fused_attn = time_it(dev, || {
        let o = flash_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), Some(&fmask))?;
        o.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
    })?;
    let comp_attn = time_it(dev, || {
        let tr = |x: &Tensor| x.transpose(1, 2);
        let o = ops::attention(&tr(q.as_tensor())?, &tr(k.as_tensor())?, &tr(v.as_tensor())?, Some(&additive))?;
        o.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
    })?;
    rows.push(Row {
        what: format!("time: masked attention B=2 L={l} H=16 Dh=64 bf16 (fwd+bwd)"),
        err: 0.0,
        tol: 1.0,
        fused_ms: fused_attn * 1e3,
        composite_ms: comp_attn * 1e3,
    });
    // the same without the mask (PyTorch: SDPA's flash kernel; bench/attn_torch.py), and Dh = 128 (wan5b's head width)
    let fused_unmasked = time_it(dev, || {
        let o = flash_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), None)?;
        o.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
    })?;
    rows.push(Row {
        what: format!("time: unmasked attention B=2 L={l} H=16 Dh=64 bf16 (fwd+bwd)"),
        err: 0.0,
        tol: 1.0,
        fused_ms: fused_unmasked * 1e3,
        composite_ms: 0.0,
    });
    {
        let (q, k, v) = (q.reshape((b, l, 8, 128))?, k.reshape((b, l, 8, 128))?, v.reshape((b, l, 8, 128))?);
        let (q, k, v) = (Var::from_tensor(&q)?, Var::from_tensor(&k)?, Var::from_tensor(&v)?);
        let fused = time_it(dev, || {
            let o = flash_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), Some(&fmask))?;
            o.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
        })?;
        rows.push(Row {
            what: format!("time: masked attention B=2 L={l} H=8 Dh=128 bf16 (fwd+bwd)"),
            err: 0.0,
            tol: 1.0,
            fused_ms: fused * 1e3,
            composite_ms: 0.0,
        });
    }
    // the deterministic backward (kernels.atomic_dq off: dQ from a second
    // kernel over query tiles) against the atomic one, both Dh = 64 and 128
    for (hh, dh) in [(16usize, 64usize), (8, 128)] {
        let (q, k, v) = (q.reshape((b, l, hh, dh))?, k.reshape((b, l, hh, dh))?, v.reshape((b, l, hh, dh))?);
        let (q, k, v) = (Var::from_tensor(&q)?, Var::from_tensor(&k)?, Var::from_tensor(&v)?);
        let step = || {
            let o = flash_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), Some(&fmask))?;
            o.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
        };
        let det = super::attention::with_atomic_dq(false, || time_it(dev, step))?;
        let atomic = super::attention::with_atomic_dq(true, || time_it(dev, step))?;
        rows.push(Row {
            what: format!("time: masked attention B=2 L={l} H={hh} Dh={dh} bf16 (fwd+bwd): deterministic dQ vs atomic"),
            err: 0.0,
            tol: 1.0,
            fused_ms: det * 1e3,
            composite_ms: atomic * 1e3,
        });
    }
    // a standard-mode generation pass: the last chunk's noisy queries (B = 1,
    // 240 + 32 tokens) against the whole sequence's keys, forward only:
    // split-KV by shape ("fused") against one split ("composite" column: the unsplit kernel)
    {
        let codes: Vec<u32> = last_chunk_queries(&layout, 2).iter().map(|t| t.code()).collect();
        let lq = codes.len();
        let cmask = FlashMask { q_tags: Tensor::from_vec(codes, lq, dev)?, k_tags: fmask.k_tags.clone(), window: 64 };
        let qc = q.as_tensor().narrow(0, 0, 1)?.narrow(1, 0, lq)?.contiguous()?;
        let (kc, vc) = (k.as_tensor().narrow(0, 0, 1)?.contiguous()?, v.as_tensor().narrow(0, 0, 1)?.contiguous()?);
        let timed = |splits| time_it(dev, || flash_attention_split(&qc, &kc, &vc, Some(&cmask), splits).map(|_| ()));
        let (split, unsplit) = (timed(KvSplits::ByShape)?, timed(KvSplits::Fixed(1))?);
        rows.push(Row {
            what: format!("time: cached attention B=1 Lq={lq} Lk={l} H=16 Dh=64 bf16 (fwd): split-KV vs unsplit"),
            err: 0.0,
            tol: 1.0,
            fused_ms: split * 1e3,
            composite_ms: unsplit * 1e3,
        });
    }
    let runs: Vec<usize> = (0..2 * fr).map(|_| hw).chain((0..2 * fr).map(|_| apf)).collect();
    let (idx, rg) = groups(&runs, dev)?;
    let x = Var::from_tensor(&randn(rng, &[b, l, dmod], dev, bf)?)?;
    let e = Var::from_tensor(&randn(rng, &[b, runs.len(), 6, dmod], dev, DType::F32)?)?;
    let fused_ln = time_it(dev, || {
        let y = x.as_tensor().apply_op2(e.as_tensor(), LnMod::new(0, 1, 1e-6, l, idx.clone()))?;
        y.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
    })?;
    let comp_ln = time_it(dev, || {
        let et = e.as_tensor().index_select(&rg, 1)?;
        let y =
            ops::ln_modulate(x.as_tensor(), &et.narrow(2, 0, 1)?.squeeze(2)?, &et.narrow(2, 1, 1)?.squeeze(2)?, 1e-6)?;
        y.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
    })?;
    rows.push(Row {
        what: "time: LN + modulate bf16 (fwd+bwd)".into(),
        err: 0.0,
        tol: 1.0,
        fused_ms: fused_ln * 1e3,
        composite_ms: comp_ln * 1e3,
    });
    let w = Var::from_tensor(&Tensor::ones(dmod, bf, dev)?)?;
    let pos = nf_model::layers::Positions::video(l, 1, 1, 0.0);
    let rope = nf_model::layers::RopeTable::new(&pos, dmod / h, 1e4, dev)?;
    let fused_rms = time_it(dev, || {
        let y = x
            .as_tensor()
            .apply_op2(w.as_tensor(), RmsRope::new(1e-6, dmod / h, l, Some((rope.cos.clone(), rope.sin.clone()))))?;
        y.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
    })?;
    let comp_rms = time_it(dev, || {
        let n = ops::rms_norm(x.as_tensor(), w.as_tensor(), 1e-6)?.reshape((b, l, h, dmod / h))?;
        let y = ops::rope_interleaved(&n, &rope.cos, &rope.sin)?;
        y.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
    })?;
    rows.push(Row {
        what: "time: RMSNorm + RoPE bf16 (fwd+bwd)".into(),
        err: 0.0,
        tol: 1.0,
        fused_ms: fused_rms * 1e3,
        composite_ms: comp_rms * 1e3,
    });
    {
        // wan5b's q norm at B = 1 (L = 2176, D = 3072, Dh = 128): the backward alone, and its dw run twice (fixed-order sums: the same bits)
        let (d5, dh5) = (3072usize, 128usize);
        let x5 = Var::from_tensor(&randn(rng, &[1, l, d5], dev, bf)?)?;
        let w5 = Var::from_tensor(&randn(rng, &[d5], dev, DType::F32)?.affine(0.2, 1.0)?.to_dtype(bf)?)?;
        let rope5 = nf_model::layers::RopeTable::new(&pos, dh5, 1e4, dev)?;
        let dy5 = randn(rng, &[1, l, d5], dev, bf)?;
        let y5 = x5
            .as_tensor()
            .apply_op2(w5.as_tensor(), RmsRope::new(1e-6, dh5, l, Some((rope5.cos.clone(), rope5.sin.clone()))))?;
        let dw = || -> candle_core::Result<Tensor> {
            let g = (y5.to_dtype(DType::F32)? * dy5.to_dtype(DType::F32)?)?.sum_all()?.backward()?;
            g.get(w5.as_tensor()).cloned().ok_or_else(|| candle_core::Error::Msg("no dw".into()))
        };
        let (a, b2) = (dw()?.to_dtype(DType::F32)?, dw()?.to_dtype(DType::F32)?);
        let diff = (&a - &b2)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        rows.push(Row::untimed(format!("RMSNorm+RoPE bf16 (1, {l}, {d5}): dw twice, max |diff|"), diff, 0.0));
        // the op's backward alone (forward once, outside the graph), against its forward
        use candle_core::CustomOp2;
        let op = RmsRope::new(1e-6, dh5, l, Some((rope5.cos.clone(), rope5.sin.clone())));
        let yf = x5.as_tensor().apply_op2_no_bwd(w5.as_tensor(), &op)?;
        let tb = time_it(dev, || op.bwd(x5.as_tensor(), w5.as_tensor(), &yf, &dy5).map(|_| ()))?;
        let tf = time_it(dev, || x5.as_tensor().apply_op2_no_bwd(w5.as_tensor(), &op).map(|_| ()))?;
        rows.push(Row {
            what: format!("time: RMSNorm + RoPE bf16 (1, {l}, {d5}), backward vs forward"),
            err: 0.0,
            tol: 1.0,
            fused_ms: tb * 1e3,
            composite_ms: tf * 1e3,
        });
    }
    let xf = Var::from_tensor(&randn(rng, &[b, l, 4 * dmod], dev, bf)?)?;
    let fused_gelu =
        time_it(dev, || xf.as_tensor().apply_op1(Gelu)?.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ()))?;
    let comp_gelu = time_it(dev, || xf.as_tensor().gelu()?.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ()))?;
    rows.push(Row {
        what: "time: GELU(tanh) (B, L, 4096) bf16 (fwd+bwd)".into(),
        err: 0.0,
        tol: 1.0,
        fused_ms: fused_gelu * 1e3,
        composite_ms: comp_gelu * 1e3,
    });
    {
        // the FFN's first Linear's bias at the small preset's shape
        let y = Var::from_tensor(&randn(rng, &[2 * l, 4096], dev, bf)?)?;
        let bb = Var::from_tensor(&randn(rng, &[4096], dev, bf)?)?;
        let fused = time_it(dev, || {
            y.as_tensor().apply_op2(bb.as_tensor(), BiasAdd)?.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
        })?;
        let comp = time_it(dev, || {
            y.as_tensor().broadcast_add(bb.as_tensor())?.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
        })?;
        rows.push(Row {
            what: format!("time: bias add ({}, 4096) bf16 (fwd+bwd)", 2 * l),
            err: 0.0,
            tol: 1.0,
            fused_ms: fused * 1e3,
            composite_ms: comp * 1e3,
        });
    }
    {
        // the FFN's first Linear at the small preset's shape: cuBLASLt with the bias vs candle's matmul + fused bias add
        let x = Var::from_tensor(&randn(rng, &[2 * l, dmod], dev, bf)?)?;
        let w = Var::from_tensor(&(randn(rng, &[4096, dmod], dev, DType::F32)? * 0.03)?.to_dtype(bf)?)?;
        let bb = Var::from_tensor(&randn(rng, &[4096], dev, bf)?)?;
        let lt = time_it(dev, || {
            x.as_tensor()
                .apply_op3(w.as_tensor(), bb.as_tensor(), LinearBias)?
                .to_dtype(DType::F32)?
                .sum_all()?
                .backward()
                .map(|_| ())
        })?;
        let two = time_it(dev, || {
            let y = x.as_tensor().matmul(&w.as_tensor().t()?)?.apply_op2(bb.as_tensor(), BiasAdd)?;
            y.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
        })?;
        rows.push(Row {
            what: format!(
                "time: Linear {dmod}→4096 on ({}, {dmod}) bf16, cuBLASLt vs matmul + bias add (fwd+bwd)",
                2 * l
            ),
            err: 0.0,
            tol: 1.0,
            fused_ms: lt * 1e3,
            composite_ms: two * 1e3,
        });
    }
    // AdamW over the small preset's 382M parameters (MCP on)
    {
        let n = 382_000_000usize;
        let cfg = nf_worker_optim_cfg();
        let g = Tensor::randn(0f32, 1.0, n, dev)?;
        let p = Tensor::randn(0f32, 1.0, n, dev)?;
        let mut fused = crate::optim::AdamW::new(&cfg, p.clone())?;
        let t_f = time_it(dev, || fused.step(&g, 1.0, 1e-4))?;
        drop(fused);
        let mut comp = crate::optim::AdamW::new(&cfg, p.clone())?;
        comp.master = comp.master.contiguous()?;
        let mut comp = CompositeAdamW(comp);
        let t_c = time_it(dev, || comp.step(&g))?;
        rows.push(Row {
            what: "time: AdamW step, 382M fp32 parameters".into(),
            err: 0.0,
            tol: 1.0,
            fused_ms: t_f * 1e3,
            composite_ms: t_c * 1e3,
        });
    }
    Ok(())
}

/// The attention timings' inputs at the small preset's shapes: training's
/// tags of 8 frames of 120 video and 16 action tokens in chunks of 2 (L =
/// 2176) as a window-64 mask, and bf16 q, k, v of B = 2, width 1024.
fn timing_inputs(rng: &mut Rng, dev: &Device) -> candle_core::Result<(FlashMask, [Tensor; 3])> {
    let layout = SequenceLayout { frames: 8, video_per_frame: 120, actions_per_frame: 16 };
    let l = layout.len();
    let codes: Vec<u32> = layout.tags(2).iter().map(|t| t.code()).collect();
    let tq = Tensor::from_vec(codes, l, dev)?;
    let fmask = FlashMask { q_tags: tq.clone(), k_tags: tq, window: 64 };
    let [q, k, v] = [(); 3].map(|_| randn(rng, &[2, l, 1024], dev, DType::BF16));
    Ok((fmask, [q?, k?, v?]))
}

/// The flash kernels timed at the small preset's sequence (B = 2, L = 2176,
/// window 64), deterministic dQ, keys unsplit, at Dh 64 (16 heads) and 128
/// (8): `f(dh, time)` where `time(tiles)` gives the masked
/// self-attention's forward + backward, its forward alone, and an unmasked
/// cross-attention forward (L queries against 512 text keys), in seconds,
/// with the query tiles `tiles` and the switches in effect at the call.
fn attention_timings(
    rng: &mut Rng,
    dev: &Device,
    mut f: impl FnMut(usize, &dyn Fn(QueryRows) -> candle_core::Result<[f64; 3]>) -> candle_core::Result<()>,
) -> candle_core::Result<()> {
    let (fmask, [q, k, v]) = timing_inputs(rng, dev)?;
    let (b, l) = (q.dim(0)?, q.dim(1)?);
    for (hh, dh) in [(16usize, 64usize), (8, 128)] {
        let (q, k, v) = (q.reshape((b, l, hh, dh))?, k.reshape((b, l, hh, dh))?, v.reshape((b, l, hh, dh))?);
        let (q, k, v) = (Var::from_tensor(&q)?, Var::from_tensor(&k)?, Var::from_tensor(&v)?);
        let (kt, vt) = (k.as_tensor().narrow(1, 0, 512)?.contiguous()?, v.as_tensor().narrow(1, 0, 512)?.contiguous()?);
        let fwd_bwd = |tiles| {
            super::attention::with_atomic_dq(false, || {
                time_it(dev, || {
                    let o = flash_attention_tiled(
                        q.as_tensor(),
                        k.as_tensor(),
                        v.as_tensor(),
                        Some(&fmask),
                        KvSplits::Fixed(1),
                        tiles,
                    )?;
                    o.to_dtype(DType::F32)?.sum_all()?.backward().map(|_| ())
                })
            })
        };
        let fwd = |tiles, (kk, vv): (&Tensor, &Tensor), mask: Option<&FlashMask>| {
            time_it(dev, || flash_attention_tiled(q.as_tensor(), kk, vv, mask, KvSplits::Fixed(1), tiles).map(|_| ()))
        };
        let time = |tiles| -> candle_core::Result<[f64; 3]> {
            Ok([
                fwd_bwd(tiles)?,
                fwd(tiles, (k.as_tensor(), v.as_tensor()), Some(&fmask))?,
                fwd(tiles, (&kt, &vt), None)?,
            ])
        };
        f(dh, &time)?;
    }
    Ok(())
}

/// Timing rows of [`attention_timings`]' three timings at head width `dh`:
/// `new` (s) against `base` (s), the comparison named by `vs`.
fn timing_rows(rows: &mut Vec<Row>, dh: usize, vs: &str, new: [f64; 3], base: [f64; 3]) {
    let (hh, l) = (1024 / dh, 2176);
    let names = [
        format!("masked attention B=2 L={l} H={hh} Dh={dh} bf16 (fwd+bwd, deterministic dQ)"),
        format!("masked attention B=2 L={l} H={hh} Dh={dh} bf16 (fwd)"),
        format!("cross-attention B=2 Lq={l} Lk=512 H={hh} Dh={dh} bf16 (fwd)"),
    ];
    for (i, what) in names.iter().enumerate() {
        rows.push(Row {
            what: format!("time: {what}: {vs}"),
            err: 0.0,
            tol: 1.0,
            fused_ms: new[i] * 1e3,
            composite_ms: base[i] * 1e3,
        });
    }
}

/// The 128-query flash tiles (two 16-row tiles a warp, kernels.flash_mt2)
/// against the 64-query ones ([`attention_timings`]); at Dh = 128 both
/// 128-query forwards (32- and 64-key tiles).
pub(super) fn tall_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    attention_timings(rng, dev, |dh, time| {
        let short = time(QueryRows::Short)?;
        let kinds: &[(QueryRows, &str)] = if dh == 128 {
            &[(QueryRows::Tall, "32-key"), (QueryRows::TallKeys64, "64-key")]
        } else {
            &[(QueryRows::Tall, "64-key")]
        };
        for &(tiles, keys) in kinds {
            timing_rows(rows, dh, &format!("128-query tiles ({keys} forward) vs 64-query"), time(tiles)?, short);
        }
        Ok(())
    })
}

/// The wgmma flash kernels (kernels.flash_wgmma: the forward and the
/// deterministic backward) against the mma.sync ones, 64-query tiles both
/// ([`attention_timings`]).
pub(super) fn wgmma_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    attention_timings(rng, dev, |dh, time| {
        let mma = super::attention::with_wgmma(false, || time(QueryRows::Short))?;
        let wg = super::attention::with_wgmma(true, || time(QueryRows::Short))?;
        timing_rows(rows, dh, "wgmma vs mma.sync", wg, mma);
        Ok(())
    })
}

/// The 32-key forward and dQ kernels (kernels.flash_k32, D = 128) against
/// the 64-key ones, 64-query tiles both ([`attention_timings`]).
pub(super) fn k32_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    attention_timings(rng, dev, |dh, time| {
        if dh != 128 {
            return Ok(());
        }
        let k64 = super::attention::with_k32(false, || time(QueryRows::Short))?;
        let k32 = super::attention::with_k32(true, || time(QueryRows::Short))?;
        timing_rows(rows, dh, "32-key vs 64-key tiles", k32, k64);
        Ok(())
    })
}
