//! The optimizer's kernels (multi-tensor AdamW, the norms of its parts)
//! and the memory pool, against their composites.
#![allow(unused_imports)] // the shared imports

use super::*;

/// The pool's rows (a [`super::Section`]: it draws nothing).
pub(super) fn pool_section(_: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    pool_rows(dev, rows)
}

/// The tensor-op AdamW update (what runs without the fused kernel), for timing.
pub(super) struct CompositeAdamW(pub(super) crate::optim::AdamW);

impl CompositeAdamW {
    pub(super) fn step(&mut self, g: &Tensor) -> candle_core::Result<()> {
        let o = &mut self.0;
        let c = o.cfg.clone();
        o.t += 1;
        o.m = ((&o.m * c.beta1)? + (g * (1.0 - c.beta1))?)?;
        o.v = ((&o.v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
        let bc1 = 1.0 - c.beta1.powi(o.t as i32);
        let bc2 = 1.0 - c.beta2.powi(o.t as i32);
        let denom = ((&o.v / bc2)?.sqrt()? + c.eps)?;
        let update = ((&o.m / bc1)? / denom)?;
        o.master = ((&o.master * (1.0 - 1e-4 * c.weight_decay))? - (update * 1e-4)?)?;
        Ok(())
    }
}

/// The multi-tensor optimizer kernels (one launch over many parts) against
/// the per-part launches on the same values: the same bits (tol 0), over
/// parts of odd sizes with an empty one, twice: a master of n % 4 = 2 values
/// (every AdamW tile element by element) and one of n % 4 = 0 (whole tiles
/// vectorised, parts starting off their 8-value boundaries among them); then
/// both timed over 600 parts of 600k values (the small preset's count of
/// parameter tensors).
pub(super) fn multi_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    multi_rows_over(&[70_001, 0, 1, 300, 1 << 16, (1 << 17) + 3, 5], rng, dev, rows)?;
    multi_rows_over(&[70_001, 0, 1, 300, 1 << 16, (1 << 17) + 3, 7], rng, dev, rows)
}

/// [`multi_rows`] over parts of these sizes.
fn multi_rows_over(sizes: &[usize], rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    use nf_model::cuda::multi;
    // in f64: the squared norms come back as f64 scalars
    let maxdiff = |a: &Tensor, b: &Tensor| -> candle_core::Result<f64> {
        (a - b)?.abs()?.max_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()
    };
    let run_both = |f: &mut dyn FnMut(bool) -> candle_core::Result<Tensor>| -> candle_core::Result<f64> {
        multi::force(Some(false));
        let each = f(false);
        multi::force(Some(true));
        let one = f(true);
        multi::force(None);
        maxdiff(&one?, &each?)
    };
    let n: usize = sizes.iter().sum();
    let np = sizes.len();
    let cut = |g: &Tensor| -> candle_core::Result<Vec<(usize, Tensor)>> {
        let mut at = 0;
        sizes
            .iter()
            .map(|&k| {
                let part = (at, g.narrow(0, at, k)?.force_contiguous()?);
                at += k;
                Ok(part)
            })
            .collect()
    };
    let cfg = nf_worker_optim_cfg();
    let p0 = randn(rng, &[n], dev, DType::F32)?;
    for dt in [DType::F32, DType::BF16] {
        let grads = (0..3).map(|_| randn(rng, &[n], dev, dt)).collect::<candle_core::Result<Vec<_>>>()?;
        let diff = run_both(&mut |_| {
            let mut o = crate::optim::AdamW::new(&cfg, p0.clone())?;
            for (i, g) in grads.iter().enumerate() {
                o.step_parts(&cut(g)?, 0.7, 1e-3 * (i + 1) as f64)?;
            }
            Tensor::cat(&[&o.master, &o.m, &o.v], 0)
        })?;
        rows.push(Row::untimed(
            format!("AdamW multi-tensor = per part, {dt:?} gradients, {np} parts of {n} (max abs diff)"),
            diff,
            0.0,
        ));
        let parts: Vec<Tensor> = cut(&grads[0])?.into_iter().map(|(_, g)| g).collect();
        let diff = run_both(&mut |_| Tensor::new(&[crate::flat::sumsq_parts(&parts)?], &Device::Cpu))?;
        rows.push(Row::untimed(
            format!("squared norm multi-tensor = per part, {dt:?}, {np} parts of {n} (abs diff)"),
            diff,
            0.0,
        ));
        let params = sizes
            .iter()
            .filter(|&&k| k > 0)
            .map(|&k| Tensor::zeros(k, dt, dev))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let offs: Vec<usize> = sizes
            .iter()
            .scan(0, |at, &k| {
                let o = *at;
                *at += k;
                Some((o, k))
            })
            .filter(|&(_, k)| k > 0)
            .map(|(o, _)| o)
            .collect();
        if !multi::cast_into_parts(&params.iter().collect::<Vec<_>>(), &offs, &p0)? {
            candle_core::bail!("the multi-tensor cast refused parameters of one dtype");
        }
        let got = Tensor::cat(&params, 0)?.to_dtype(DType::F32)?;
        rows.push(Row::untimed(
            format!("master into {dt:?} parameters ({n}), multi-tensor = to_dtype (max abs diff)"),
            maxdiff(&got, &p0.to_dtype(dt)?.to_dtype(DType::F32)?)?,
            0.0,
        ));
        // the step writing the parameters as it goes = the step, then the cast
        for pdt in [DType::F32, DType::BF16] {
            let fresh = || {
                sizes
                    .iter()
                    .filter(|&&k| k > 0)
                    .map(|&k| Tensor::zeros(k, pdt, dev))
                    .collect::<candle_core::Result<Vec<_>>>()
            };
            let (pa, pb) = (fresh()?, fresh()?);
            multi::force(Some(true));
            let both = (|| -> candle_core::Result<(Tensor, Tensor)> {
                let (mut a, mut b) =
                    (crate::optim::AdamW::new(&cfg, p0.clone())?, crate::optim::AdamW::new(&cfg, p0.clone())?);
                for (i, g) in grads.iter().enumerate() {
                    let lr = 1e-3 * (i + 1) as f64;
                    a.step_parts(&cut(g)?, 0.7, lr)?;
                    if !multi::cast_into_parts(&pa.iter().collect::<Vec<_>>(), &offs, &a.master)? {
                        candle_core::bail!("the multi-tensor cast refused {pdt:?} parameters");
                    }
                    if !b.step_parts_into(&cut(g)?, 0.7, lr, Some((&pb.iter().collect::<Vec<_>>(), &offs)))? {
                        candle_core::bail!("the AdamW step did not write {pdt:?} parameters covering its master");
                    }
                }
                let state = |o: &crate::optim::AdamW| Tensor::cat(&[&o.master, &o.m, &o.v], 0);
                let params = |p: &[Tensor]| Tensor::cat(p, 0)?.to_dtype(DType::F32);
                Ok((Tensor::cat(&[state(&a)?, params(&pa)?], 0)?, Tensor::cat(&[state(&b)?, params(&pb)?], 0)?))
            })();
            multi::force(None);
            let (a, b) = both?;
            rows.push(Row { what: format!("AdamW multi-tensor writing {pdt:?} parameters = AdamW, then the cast ({dt:?} gradients, {n} values; state and parameters, max abs diff)"), err: maxdiff(&a, &b)?, tol: 0.0, fused_ms: 0.0, composite_ms: 0.0 });
        }
    }
    Ok(())
}

/// The multi-tensor optimizer timed against the per-part launches over 600
/// bf16 gradient parts of 600k values (~7 GiB with the state): last in
/// [`run`], so every correctness row has run before it; the earlier
/// sections' freed memory goes back to the driver first, and an
/// allocation that fails says what the pool held. The parts are cut with
/// `force_contiguous`: with candle's `copy`, each of the 600 held a clone
/// of the whole 0.7 GB gradient, which filled an H100 (the out-of-memory
/// that stopped this section on a device twice; bench/results/LOG.md).
pub(super) fn multi_timing_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let (np, k) = (600usize, 600_000usize);
    let Device::Cuda(cuda) = dev else { candle_core::bail!("multi-tensor rows need a CUDA device") };
    nf_model::cuda::pool::trim(cuda)?;
    let held = nf_model::cuda::pool::current(cuda)?;
    multi_timing(rng, dev, rows, np, k).map_err(|e| {
        let now = nf_model::cuda::pool::current(cuda).map_or("unknown".into(), |(u, h)| format!("{:.2} GiB in use, {:.2} held", u as f64 / GIB, h as f64 / GIB));
        candle_core::Error::Msg(format!("multi-tensor timing over {np} parts of {k} values (pool before: {:.2} GiB in use, {:.2} held; now {now}): {e}", held.0 as f64 / GIB, held.1 as f64 / GIB))
    })
}

const GIB: f64 = (1u64 << 30) as f64;

/// An allocation larger than any freed block while the pool holds most of
/// the device's memory in freed 256 MiB blocks (kept: the pool retains
/// freed memory): it must succeed, as in PyTorch's caching allocator — the
/// vendored candle allocator trims the pool and retries when the driver
/// reports out of memory (`candle_core::cuda_backend::oom_retries`).
pub(super) fn pool_rows(dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let Device::Cuda(cuda) = dev else { candle_core::bail!("pool rows need a CUDA device") };
    nf_model::cuda::pool::trim(cuda)?;
    let (free, _) = cuda
        .cuda_stream()
        .context()
        .mem_get_info()
        .map_err(|e| candle_core::Error::Msg(format!("device memory: {e}")))?;
    let chunk = 256usize << 20;
    {
        let blocks = (0..free / 100 * 85 / chunk)
            .map(|_| Tensor::zeros(chunk, DType::U8, dev))
            .collect::<candle_core::Result<Vec<_>>>()?;
        dev.synchronize()?;
        drop(blocks);
    }
    let (_, held) = nf_model::cuda::pool::current(cuda)?;
    let before = candle_core::cuda_backend::oom_retries();
    let want = free / 100 * 60;
    let got = Tensor::zeros(want, DType::U8, dev).and_then(|t| dev.synchronize().map(|_| t));
    let retried = candle_core::cuda_backend::oom_retries() - before;
    let what = |outcome: String| {
        format!("allocating {:.1} GiB while the pool holds {:.1} GiB in freed 256 MiB blocks: {outcome} ({retried} allocation retried after trimming the pool)", want as f64 / GIB, held as f64 / GIB)
    };
    rows.push(match got {
        Ok(t) => {
            drop(t);
            Row::untimed(what("allocated".into()), 0.0, 0.0)
        }
        Err(e) => Row::untimed(what(format!("failed: {}", e.to_string().lines().next().unwrap_or(""))), 1.0, 0.0),
    });
    nf_model::cuda::pool::trim(cuda)
}

/// Both optimizer paths timed over `np` bf16 gradient parts of `k` values.
fn multi_timing(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>, np: usize, k: usize) -> candle_core::Result<()> {
    use nf_model::cuda::multi;
    let cfg = nf_worker_optim_cfg();
    let g = randn(rng, &[np * k], dev, DType::BF16)?;
    let parts: Vec<(usize, Tensor)> =
        (0..np).map(|i| Ok((i * k, g.narrow(0, i * k, k)?.force_contiguous()?))).collect::<candle_core::Result<_>>()?;
    let grads: Vec<Tensor> = parts.iter().map(|(_, g)| g.clone()).collect();
    let mut o = crate::optim::AdamW::new(&cfg, randn(rng, &[np * k], dev, DType::F32)?)?;
    let mut timed = |on: bool| -> candle_core::Result<(f64, f64)> {
        multi::force(Some(on));
        let step = time_it(dev, || o.step_parts(&parts, 1.0, 1e-5));
        let norm = time_it(dev, || crate::flat::sumsq_parts(&grads).map(|_| ()));
        multi::force(None);
        Ok((step?, norm?))
    };
    let (step_each, norm_each) = timed(false)?;
    let (step_one, norm_one) = timed(true)?;
    // the step writing 600 bf16 parameters against the step, then the cast
    let params = (0..np).map(|_| Tensor::zeros(k, DType::BF16, dev)).collect::<candle_core::Result<Vec<_>>>()?;
    let (pr, offs): (Vec<&Tensor>, Vec<usize>) = params.iter().enumerate().map(|(i, p)| (p, i * k)).unzip();
    multi::force(Some(true));
    let then_cast = time_it(dev, || {
        o.step_parts(&parts, 1.0, 1e-5)?;
        multi::cast_into_parts(&pr, &offs, &o.master).map(|_| ())
    });
    let writing = time_it(dev, || o.step_parts_into(&parts, 1.0, 1e-5, Some((&pr, &offs))).map(|_| ()));
    multi::force(None);
    rows.push(Row {
        what: format!("time: AdamW multi-tensor writing {np} bf16 parameters vs AdamW, then the cast"),
        err: 0.0,
        tol: 1.0,
        fused_ms: writing? * 1e3,
        composite_ms: then_cast? * 1e3,
    });
    rows.push(Row {
        what: format!("time: AdamW over {np} bf16 parts of {k}, multi-tensor vs per part"),
        err: 0.0,
        tol: 1.0,
        fused_ms: step_one * 1e3,
        composite_ms: step_each * 1e3,
    });
    rows.push(Row {
        what: format!("time: squared norm of {np} bf16 parts of {k}, multi-tensor vs per part"),
        err: 0.0,
        tol: 1.0,
        fused_ms: norm_one * 1e3,
        composite_ms: norm_each * 1e3,
    });
    Ok(())
}

/// The bf16 kernels (their 8-wide path: D % 8 == 0, aligned) against the f32
/// composite on the same values: LN-modulate, RMSNorm + RoPE, gated
/// residual, GELU; forward and input gradients, tol 1e-2 (bf16 rounding).
pub(super) fn bf16_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let (b, runs, d, heads) = (2usize, [40usize, 90, 30], 256usize, 4usize);
    let l: usize = runs.iter().sum();
    let (idx, rg) = groups(&runs, dev)?;
    let bf = DType::BF16;
    let x16 = Var::from_tensor(&randn(rng, &[b, l, d], dev, bf)?)?;
    let x32 = Var::from_tensor(&x16.as_tensor().to_dtype(DType::F32)?)?;
    let e = (randn(rng, &[b, runs.len(), 6, d], dev, DType::F32)? * 0.3)?;
    let r = randn(rng, &[b, l, d], dev, DType::F32)?;
    let et = e.index_select(&rg, 1)?;
    let mut check = |what: &str, y16: Tensor, y32: Tensor, inputs: &[(&Var, &Var)]| -> candle_core::Result<()> {
        let g16 = (y16.to_dtype(DType::F32)? * &r)?.sum_all()?.backward()?;
        let g32 = (&y32 * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed(format!("{what} bf16 (8-wide): out"), rel(&y16, &y32)?, 1e-2));
        for (i, (a, c)) in inputs.iter().enumerate() {
            let (ga, gc) = (g16.get(a.as_tensor()), g32.get(c.as_tensor()));
            let (Some(ga), Some(gc)) = (ga, gc) else { candle_core::bail!("{what}: input {i} got no gradient") };
            rows.push(Row::untimed(format!("{what} bf16 (8-wide): d input {i}"), rel(ga, gc)?, 1e-2));
        }
        Ok(())
    };
    let y16 = x16.as_tensor().apply_op2(&e, LnMod::new(0, 1, 1e-6, l, idx.clone()))?;
    let y32 =
        ops::ln_modulate(x32.as_tensor(), &et.narrow(2, 0, 1)?.squeeze(2)?, &et.narrow(2, 1, 1)?.squeeze(2)?, 1e-6)?;
    check("LN-modulate", y16, y32, &[(&x16, &x32)])?;
    let w32 = randn(rng, &[d], dev, DType::F32)?.affine(0.2, 1.0)?;
    let w16 = w32.to_dtype(bf)?;
    let rope =
        nf_model::layers::RopeTable::new(&nf_model::layers::Positions::video(l, 1, 1, 0.0), d / heads, 1e4, dev)?;
    let y16 = x16
        .as_tensor()
        .apply_op2(&w16, RmsRope::new(1e-6, d / heads, l, Some((rope.cos.clone(), rope.sin.clone()))))?;
    let n32 = ops::rms_norm(x32.as_tensor(), &w16.to_dtype(DType::F32)?, 1e-6)?.reshape((b, l, heads, d / heads))?;
    let y32 = ops::rope_interleaved(&n32, &rope.cos, &rope.sin)?.reshape((b, l, d))?;
    check("RMSNorm+RoPE", y16, y32, &[(&x16, &x32)])?;
    let v16 = Var::from_tensor(&randn(rng, &[b, l, d], dev, bf)?)?;
    let v32 = Var::from_tensor(&v16.as_tensor().to_dtype(DType::F32)?)?;
    let y16 = x16.as_tensor().apply_op3(v16.as_tensor(), &e, Gated { ig: 2, seq: l, idx })?;
    let y32 = ops::gated_residual(x32.as_tensor(), v32.as_tensor(), &et.narrow(2, 2, 1)?.squeeze(2)?)?;
    check("gated residual", y16, y32, &[(&x16, &x32), (&v16, &v32)])?;
    let y16 = x16.as_tensor().apply_op1(Gelu)?;
    let y32 = x32.as_tensor().gelu()?;
    check("GELU", y16, y32, &[(&x16, &x32)])
}
