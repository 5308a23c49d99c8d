//! The fused norms, modulation, GELU, bias, linear and block recompute against the composite ops in f32 (exactness), then the multi-tensor optimizer and bf16 rows.
#![allow(unused_imports)] // each section uses part of the shared imports

use super::optim::{bf16_rows, multi_rows};
use super::*;

/// The fused norms, modulation, GELU, bias, linear and block recompute against the composite ops in f32 (exactness), then the multi-tensor optimizer and bf16 rows.
pub(super) fn rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let bf = DType::BF16;
    let _ = bf;
    // ---- fused norms in f32 (exactness) on a small case
    let (b, f, run, dm) = (2usize, 3usize, 5usize, 96usize);
    let runs = vec![run; 2 * f];
    let l: usize = runs.iter().sum();
    let (idx, rg) = groups(&runs, dev)?;
    let x = Var::from_tensor(&randn(rng, &[b, l, dm], dev, DType::F32)?)?;
    let e = Var::from_tensor(&(randn(rng, &[b, runs.len(), 6, dm], dev, DType::F32)? * 0.3)?)?;
    let r = randn(rng, &[b, l, dm], dev, DType::F32)?;
    let etok = |e: &Tensor| e.index_select(&rg, 1); // (B, L, 6, D)
    {
        let y = x.as_tensor().apply_op2(e.as_tensor(), LnMod::new(0, 1, 1e-6, l, idx.clone()))?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let et = etok(e.as_tensor())?;
        let yr =
            ops::ln_modulate(x.as_tensor(), &et.narrow(2, 0, 1)?.squeeze(2)?, &et.narrow(2, 1, 1)?.squeeze(2)?, 1e-6)?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed("LN-modulate f32: out", rel(&y, &yr)?, 1e-5));
        rows.push(Row::untimed(
            "LN-modulate f32: dx",
            rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            1e-4,
        ));
        rows.push(Row::untimed(
            "LN-modulate f32: de",
            rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            1e-4,
        ));
    }
    // groups longer than a block's row slices, at D = 100 (one column a thread,
    // not a multiple of the block's 32 columns) and D = 264 (8 columns a thread,
    // not a multiple of the block's 256)
    for dg in [100usize, 264] {
        let runs = [300usize, 77, 1000];
        let lg = runs.iter().sum::<usize>();
        let (idx, rg) = groups(&runs, dev)?;
        let x = Var::from_tensor(&randn(rng, &[1, lg, dg], dev, DType::F32)?)?;
        let e = Var::from_tensor(&(randn(rng, &[1, runs.len(), 6, dg], dev, DType::F32)? * 0.3)?)?;
        let r = randn(rng, &[1, lg, dg], dev, DType::F32)?;
        let y = x.as_tensor().apply_op2(e.as_tensor(), LnMod::new(3, 4, 1e-6, lg, idx.clone()))?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let et = e.as_tensor().index_select(&rg, 1)?;
        let yr =
            ops::ln_modulate(x.as_tensor(), &et.narrow(2, 3, 1)?.squeeze(2)?, &et.narrow(2, 4, 1)?.squeeze(2)?, 1e-6)?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed(
            format!("LN-modulate f32, groups of 300/77/1000 tokens, D = {dg}: de"),
            rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            1e-4,
        ));
        let yv = Var::from_tensor(&randn(rng, &[1, lg, dg], dev, DType::F32)?)?;
        let o = x.as_tensor().apply_op3(yv.as_tensor(), e.as_tensor(), Gated { ig: 2, seq: lg, idx })?;
        let g = (&o * &r)?.sum_all()?.backward()?;
        let or = ops::gated_residual(x.as_tensor(), yv.as_tensor(), &et.narrow(2, 2, 1)?.squeeze(2)?)?;
        let gr = (&or * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed(
            format!("gated residual f32, groups of 300/77/1000 tokens, D = {dg}: de"),
            rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            1e-5,
        ));
    }
    {
        let yv = Var::from_tensor(&randn(rng, &[b, l, dm], dev, DType::F32)?)?;
        let o = x.as_tensor().apply_op3(yv.as_tensor(), e.as_tensor(), Gated { ig: 2, seq: l, idx: idx.clone() })?;
        let g = (&o * &r)?.sum_all()?.backward()?;
        let et = etok(e.as_tensor())?;
        let or = ops::gated_residual(x.as_tensor(), yv.as_tensor(), &et.narrow(2, 2, 1)?.squeeze(2)?)?;
        let gr = (&or * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed("gated residual f32: out", rel(&o, &or)?, 1e-6));
        rows.push(Row::untimed(
            "gated residual f32: dy",
            rel(g.get(yv.as_tensor()).unwrap(), gr.get(yv.as_tensor()).unwrap())?,
            1e-6,
        ));
        rows.push(Row::untimed(
            "gated residual f32: de",
            rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            1e-5,
        ));
    }
    {
        let (heads, dh) = (4usize, dm / 4);
        let w = Var::from_tensor(&randn(rng, &[dm], dev, DType::F32)?.affine(0.2, 1.0)?)?;
        let pos = nf_model::layers::Positions::video(f * 2, run, 1, 0.0);
        let rope = nf_model::layers::RopeTable::new(&pos, dh, 1e4, dev)?;
        for use_rope in [true, false] {
            let op = RmsRope::new(1e-6, dh, l, use_rope.then(|| (rope.cos.clone(), rope.sin.clone())));
            let y = x.as_tensor().apply_op2(w.as_tensor(), op)?;
            let g = (&y * &r)?.sum_all()?.backward()?;
            let n = ops::rms_norm(x.as_tensor(), w.as_tensor(), 1e-6)?.reshape((b, l, heads, dh))?;
            let yr = if use_rope { ops::rope_interleaved(&n, &rope.cos, &rope.sin)? } else { n }.reshape((b, l, dm))?;
            let gr = (&yr * &r)?.sum_all()?.backward()?;
            let tag = if use_rope { "RMSNorm+RoPE" } else { "RMSNorm" };
            rows.push(Row::untimed(format!("{tag} f32: out"), rel(&y, &yr)?, 1e-5));
            rows.push(Row::untimed(
                format!("{tag} f32: dx"),
                rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
                1e-4,
            ));
            rows.push(Row::untimed(
                format!("{tag} f32: dw"),
                rel(g.get(w.as_tensor()).unwrap(), gr.get(w.as_tensor()).unwrap())?,
                1e-4,
            ));
        }
    }
    {
        let y = x.as_tensor().apply_op1(Gelu)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let yr = x.as_tensor().gelu()?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed("GELU f32: out", rel(&y, &yr)?, 1e-5));
        rows.push(Row::untimed(
            "GELU f32: dx",
            rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            1e-4,
        ));
    }

    {
        // LN with affine (cross-attention norm) through the one-group LN-modulate kernel
        let wv = Var::from_tensor(&randn(rng, &[dm], dev, DType::F32)?.affine(0.3, 1.0)?)?;
        let bv = Var::from_tensor(&randn(rng, &[dm], dev, DType::F32)?)?;
        let y = ops::layer_norm_affine(x.as_tensor(), wv.as_tensor(), bv.as_tensor(), 1e-6)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let yr = {
            let xn = ops::layer_norm(x.as_tensor(), 1e-6)?;
            xn.broadcast_mul(wv.as_tensor())?.broadcast_add(bv.as_tensor())?
        };
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed("LN affine f32: out", rel(&y, &yr)?, 1e-5));
        rows.push(Row::untimed(
            "LN affine f32: dx",
            rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            1e-4,
        ));
        rows.push(Row::untimed(
            "LN affine f32: dw",
            rel(g.get(wv.as_tensor()).unwrap(), gr.get(wv.as_tensor()).unwrap())?,
            1e-4,
        ));
        rows.push(Row::untimed(
            "LN affine f32: db",
            rel(g.get(bv.as_tensor()).unwrap(), gr.get(bv.as_tensor()).unwrap())?,
            1e-4,
        ));
    }
    {
        // fused AdamW vs the composite update, 3 steps
        let n = 100_003;
        let cfg = nf_worker_optim_cfg();
        let p0 = randn(rng, &[n], dev, DType::F32)?;
        let mut fused = crate::optim::AdamW::new(&cfg, p0.clone())?;
        let mut comp = crate::optim::AdamW::new(&cfg, p0.to_device(&Device::Cpu)?)?;
        for i in 0..3 {
            let g = randn(rng, &[n], dev, DType::F32)?;
            // the device steps bucket by bucket (offsets into the packed state), as the trainer does
            let k = n / 3 + 1;
            fused.step_parts(&[(0, g.narrow(0, 0, k)?), (k, g.narrow(0, k, n - k)?)], 0.7, 1e-3 * (i + 1) as f64)?;
            comp.step(&g.to_device(&Device::Cpu)?, 0.7, 1e-3 * (i + 1) as f64)?;
        }
        rows.push(Row::untimed(
            "AdamW fused f32: master",
            rel(&fused.master.to_device(&Device::Cpu)?, &comp.master)?,
            1e-6,
        ));
        rows.push(Row::untimed("AdamW fused f32: exp_avg_sq", rel(&fused.v.to_device(&Device::Cpu)?, &comp.v)?, 1e-6));
    }
    {
        // the Linear's bias add: rows of 300 (not a multiple of the block), 1001 rows (> one chunk of the bias gradient)
        let x = Var::from_tensor(&randn(rng, &[1001, 300], dev, DType::F32)?)?;
        let bv = Var::from_tensor(&randn(rng, &[300], dev, DType::F32)?)?;
        let r = randn(rng, &[1001, 300], dev, DType::F32)?;
        let y = x.as_tensor().apply_op2(bv.as_tensor(), BiasAdd)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let yr = x.as_tensor().broadcast_add(bv.as_tensor())?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row::untimed("bias add f32: out", rel(&y, &yr)?, 1e-7));
        rows.push(Row::untimed(
            "bias add f32: dx",
            rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            1e-7,
        ));
        rows.push(Row::untimed(
            "bias add f32: db",
            rel(g.get(bv.as_tensor()).unwrap(), gr.get(bv.as_tensor()).unwrap())?,
            1e-5,
        ));
    }
    {
        // the cuBLASLt Linear (bias in the epilogue) against the f32 composite, and run twice: the same bits
        let (n, k, m) = (1000, 320, 192);
        let x = Var::from_tensor(&randn(rng, &[n, k], dev, DType::BF16)?)?;
        let w = Var::from_tensor(&(randn(rng, &[m, k], dev, DType::F32)? * 0.05)?.to_dtype(DType::BF16)?)?;
        let bv = Var::from_tensor(&randn(rng, &[m], dev, DType::BF16)?)?;
        let r = randn(rng, &[n, m], dev, DType::F32)?;
        let y = x.as_tensor().apply_op3(w.as_tensor(), bv.as_tensor(), LinearBias)?;
        let y2 = x.as_tensor().apply_op3(w.as_tensor(), bv.as_tensor(), LinearBias)?;
        let g = (y.to_dtype(DType::F32)? * &r)?.sum_all()?.backward()?;
        let (xf, wf, bf32) = (
            x.as_tensor().to_dtype(DType::F32)?,
            w.as_tensor().to_dtype(DType::F32)?,
            bv.as_tensor().to_dtype(DType::F32)?,
        );
        let (xr, wr, br) = (Var::from_tensor(&xf)?, Var::from_tensor(&wf)?, Var::from_tensor(&bf32)?);
        let yr = xr.as_tensor().matmul(&wr.as_tensor().t()?)?.broadcast_add(br.as_tensor())?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        let d = |t: &Tensor| (t.to_dtype(DType::F64)? - y.to_dtype(DType::F64)?)?.abs()?.max_all()?.to_scalar::<f64>();
        rows.push(Row::untimed("Linear cuBLASLt bf16: out", rel(&y, &yr)?, 1e-2));
        rows.push(Row::untimed("Linear cuBLASLt bf16: twice, max |diff|", d(&y2)?, 0.0));
        rows.push(Row::untimed(
            "Linear cuBLASLt bf16: dx",
            rel(g.get(x.as_tensor()).unwrap(), gr.get(xr.as_tensor()).unwrap())?,
            1e-2,
        ));
        rows.push(Row::untimed(
            "Linear cuBLASLt bf16: dW",
            rel(g.get(w.as_tensor()).unwrap(), gr.get(wr.as_tensor()).unwrap())?,
            1e-2,
        ));
        rows.push(Row::untimed(
            "Linear cuBLASLt bf16: db",
            rel(g.get(bv.as_tensor()).unwrap(), gr.get(br.as_tensor()).unwrap())?,
            1e-2,
        ));
    }
    {
        // a world of one steps from bf16 gradients as they are: the same bits as from their f32 copies
        let n = 70_001;
        let cfg = nf_worker_optim_cfg();
        let p0 = randn(rng, &[n], dev, DType::F32)?;
        let mut from16 = crate::optim::AdamW::new(&cfg, p0.clone())?;
        let mut from32 = crate::optim::AdamW::new(&cfg, p0)?;
        for i in 0..2 {
            let g = randn(rng, &[n], dev, DType::BF16)?;
            let k = n / 2;
            let lr = 1e-3 * (i + 1) as f64;
            from16.step_parts(&[(0, g.narrow(0, 0, k)?), (k, g.narrow(0, k, n - k)?)], 0.7, lr)?;
            from32.step(&g.to_dtype(DType::F32)?, 0.7, lr)?;
        }
        let diff = (&from16.master - &from32.master)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        rows.push(Row::untimed("AdamW from bf16 gradients = from f32 copies (max abs diff)", diff, 0.0));
    }
    {
        // squared norms read in place (f32 and bf16, parts of several rows) vs f64 on the host
        let parts = [
            randn(rng, &[(1 << 16) * 3 + 77], dev, DType::F32)?,
            randn(rng, &[1000], dev, DType::BF16)?,
            randn(rng, &[1 << 17], dev, DType::BF16)?,
        ];
        let want: f64 = parts
            .iter()
            .map(|p| p.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_device(&Device::Cpu)?.to_scalar::<f64>())
            .sum::<candle_core::Result<f64>>()?;
        let got = crate::flat::sumsq_parts(&parts)?;
        rows.push(Row::untimed("squared norm of f32 + bf16 parts (in-place rows)", (got - want).abs() / want, 1e-5));
    }
    for dt in [DType::BF16, DType::F32] {
        // master values into a parameter in place: the same values as to_dtype
        let src = randn(rng, &[10_000], dev, DType::F32)?;
        let param = Tensor::zeros((40, 50), dt, dev)?;
        param.inplace_op2(&src.narrow(0, 3000, 2000)?, &nf_model::cuda::fused::CastInto)?;
        let want = src.narrow(0, 3000, 2000)?.reshape((40, 50))?.to_dtype(dt)?;
        let diff =
            (param.to_dtype(DType::F32)? - want.to_dtype(DType::F32)?)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        rows.push(Row::untimed(format!("master into a {dt:?} parameter in place (max abs diff)"), diff, 0.0));
    }
    multi_rows(rng, dev, rows)?;
    bf16_rows(rng, dev, rows)?;

    {
        // activation recomputation on the device: a tiny model's gradients, recomputed vs stored
        let cfg = nf_model::ModelConfig::tiny();
        let model = nf_model::WanModel::init(&cfg, 5, DType::F32, dev).map_err(candle_core::Error::wrap)?;
        let batch = crate::tools::bench::synthetic_batch(&cfg, 2, 5, 4, 4, dev)?;
        let dims = batch.dims(&cfg).map_err(candle_core::Error::wrap)?;
        let mut oc = nf_model::ObjectiveConfig::default();
        oc.mcp_loss_weights.truncate(cfg.mcp.depths);
        let plain = nf_model::Objective::new(&oc);
        oc.recompute = nf_model::Recompute::Blocks;
        let ckpt = nf_model::Objective::new(&oc);
        let d = plain.sample_draws(&model, &dims, 1, 0, 0).map_err(candle_core::Error::wrap)?;
        let grads = |o: &nf_model::Objective| -> candle_core::Result<Tensor> {
            let g = o.forward_train(&model, &batch, &d).map_err(candle_core::Error::wrap)?.backward()?;
            let parts = model
                .params
                .vars()
                .iter()
                .map(|(_, v)| {
                    g.get(v.as_tensor())
                        .map(|t| t.flatten_all())
                        .unwrap_or_else(|| v.as_tensor().zeros_like()?.flatten_all())
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            Tensor::cat(&parts, 0)
        };
        rows.push(Row::untimed(
            "block recompute f32: every parameter's gradient",
            rel(&grads(&ckpt)?, &grads(&plain)?)?,
            1e-5,
        ));
    }

    Ok(())
}
