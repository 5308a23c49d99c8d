//! `worker check-kernels` (feature `cuda`): each fused CUDA kernel against
//! the composite candle implementation of the same function, forward and
//! backward, on fresh random inputs — relative errors ‖a − b‖/‖b‖ — and
//! the time of both (fwd+bwd, median of 10 after warm-up) at the small
//! preset's shapes.

use std::time::Instant;

use candle_core::{DType, Device, Tensor, Var, D};
use nf_model::cuda::flash::{flash_attention, FlashMask};
use nf_model::cuda::fused::{BiasAdd, Gated, Gelu, GroupIndex, LnMod, RmsRope};
use nf_model::cuda::gemm::LinearBias;
use nf_model::mask::{BlockMask, SequenceLayout};
use nf_model::ops;
use nf_model::Rng;

fn randn(rng: &mut Rng, shape: &[usize], dev: &Device, dt: DType) -> candle_core::Result<Tensor> {
    let n: usize = shape.iter().product();
    Tensor::from_vec(rng.normals_f32(n), shape, dev)?.to_dtype(dt)
}

fn rel(a: &Tensor, b: &Tensor) -> candle_core::Result<f64> {
    let a = a.to_dtype(DType::F64)?;
    let b = b.to_dtype(DType::F64)?;
    let num = (&a - &b)?.sqr()?.sum_all()?.to_scalar::<f64>()?;
    let den = b.sqr()?.sum_all()?.to_scalar::<f64>()?;
    Ok((num / den.max(1e-300)).sqrt())
}

/// Median seconds of `f` over 10 device-synchronised runs after 3 warm-up runs.
pub(crate) fn time_it(dev: &Device, mut f: impl FnMut() -> candle_core::Result<()>) -> candle_core::Result<f64> {
    for _ in 0..3 {
        f()?;
    }
    dev.synchronize()?;
    let mut ts = vec![];
    for _ in 0..10 {
        let t0 = Instant::now();
        f()?;
        dev.synchronize()?;
        ts.push(t0.elapsed().as_secs_f64());
    }
    ts.sort_by(f64::total_cmp);
    Ok(ts[ts.len() / 2])
}

/// A row of the report.
pub struct Row {
    pub what: String,
    pub err: f64,
    pub tol: f64,
    pub fused_ms: f64,
    pub composite_ms: f64,
}

/// Token → group map for `runs` consecutive groups of `run` tokens.
fn groups(runs: &[usize], dev: &Device) -> candle_core::Result<(GroupIndex, Tensor)> {
    let mut rg = vec![];
    let mut gs = vec![0u32];
    for (g, &r) in runs.iter().enumerate() {
        rg.extend(std::iter::repeat_n(g as u32, r));
        gs.push(rg.len() as u32);
    }
    let l = rg.len();
    let row_group = Tensor::from_vec(rg, l, dev)?;
    let group_start = Tensor::from_vec(gs, runs.len() + 1, dev)?;
    Ok((GroupIndex { row_group: row_group.clone(), group_start, groups: runs.len() }, row_group))
}

fn nf_worker_optim_cfg() -> crate::optim::OptimizerConfig {
    crate::optim::OptimizerConfig { weight_decay: 0.1, ..Default::default() }
}

/// Every check and timing, in order, into `rows` (kept when a later one fails).
pub fn run(dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
    let mut rng = Rng::new(2026);
    let bf = DType::BF16;

    // ---- flash attention: masked self-attention (training layout) and unmasked cross-attention
    for (d, heads, frames, hw, apf, m, window) in [
        (16usize, 4usize, 4usize, 16usize, 2usize, 2usize, 64usize),
        (64, 4, 8, 30, 4, 2, 3),
        (128, 2, 5, 24, 0, 1, 64),
    ] {
        let layout = SequenceLayout { frames, video_per_frame: hw, actions_per_frame: apf };
        let l = layout.len();
        let tags = layout.tags(m);
        let codes: Vec<u32> = tags.iter().map(|t| (t.block as u32) * 2 + t.noisy as u32).collect();
        let tq = Tensor::from_vec(codes.clone(), l, dev)?;
        let mask = FlashMask { q_tags: tq.clone(), k_tags: tq, window };
        let additive = BlockMask::from_tags(&tags, &tags, window).additive(dev)?;
        let b = 2;
        let q = Var::from_tensor(&randn(&mut rng, &[b, l, heads, d], dev, bf)?)?;
        let k = Var::from_tensor(&randn(&mut rng, &[b, l, heads, d], dev, bf)?)?;
        let v = Var::from_tensor(&randn(&mut rng, &[b, l, heads, d], dev, bf)?)?;
        let r = randn(&mut rng, &[b, l, heads, d], dev, DType::F32)?;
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
            rows.push(Row {
                what: format!("flash self-attn D={d} L={l} M={m} w={window}: {what}"),
                err: e,
                tol: 2e-2,
                fused_ms: 0.0,
                composite_ms: 0.0,
            });
        }
    }
    {
        let (b, lq, lk, h, d) = (2, 150, 77, 4, 64);
        let q = Var::from_tensor(&randn(&mut rng, &[b, lq, h, d], dev, bf)?)?;
        let k = Var::from_tensor(&randn(&mut rng, &[b, lk, h, d], dev, bf)?)?;
        let v = Var::from_tensor(&randn(&mut rng, &[b, lk, h, d], dev, bf)?)?;
        let r = randn(&mut rng, &[b, lq, h, d], dev, DType::F32)?;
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
        rows.push(Row {
            what: "flash cross-attn Lq=150 Lk=77: out".into(),
            err: rel(&out, &reff)?,
            tol: 2e-2,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        for (what, a, r) in [("dq", &q, &qv), ("dk", &k, &kv), ("dv", &v, &vv)] {
            let e = rel(g.get(a.as_tensor()).unwrap(), gr.get(r.as_tensor()).unwrap())?;
            rows.push(Row {
                what: format!("flash cross-attn: {what}"),
                err: e,
                tol: 2e-2,
                fused_ms: 0.0,
                composite_ms: 0.0,
            });
        }
    }

    // ---- fused norms in f32 (exactness) on a small case
    let (b, f, run, dm) = (2usize, 3usize, 5usize, 96usize);
    let runs = vec![run; 2 * f];
    let l: usize = runs.iter().sum();
    let (idx, rg) = groups(&runs, dev)?;
    let x = Var::from_tensor(&randn(&mut rng, &[b, l, dm], dev, DType::F32)?)?;
    let e = Var::from_tensor(&(randn(&mut rng, &[b, runs.len(), 6, dm], dev, DType::F32)? * 0.3)?)?;
    let r = randn(&mut rng, &[b, l, dm], dev, DType::F32)?;
    let etok = |e: &Tensor| e.index_select(&rg, 1); // (B, L, 6, D)
    {
        let y = x.as_tensor().apply_op2(e.as_tensor(), LnMod::new(0, 1, 1e-6, l, idx.clone()))?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let et = etok(e.as_tensor())?;
        let yr =
            ops::ln_modulate(x.as_tensor(), &et.narrow(2, 0, 1)?.squeeze(2)?, &et.narrow(2, 1, 1)?.squeeze(2)?, 1e-6)?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row {
            what: "LN-modulate f32: out".into(),
            err: rel(&y, &yr)?,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "LN-modulate f32: dx".into(),
            err: rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            tol: 1e-4,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "LN-modulate f32: de".into(),
            err: rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            tol: 1e-4,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        // groups longer than a block's 32 token slices, and D = 100 (not a multiple of the block's 32 columns)
        let runs = [300usize, 77, 1000];
        let (lg, dg) = (runs.iter().sum::<usize>(), 100usize);
        let (idx, rg) = groups(&runs, dev)?;
        let x = Var::from_tensor(&randn(&mut rng, &[1, lg, dg], dev, DType::F32)?)?;
        let e = Var::from_tensor(&(randn(&mut rng, &[1, runs.len(), 6, dg], dev, DType::F32)? * 0.3)?)?;
        let r = randn(&mut rng, &[1, lg, dg], dev, DType::F32)?;
        let y = x.as_tensor().apply_op2(e.as_tensor(), LnMod::new(3, 4, 1e-6, lg, idx.clone()))?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let et = e.as_tensor().index_select(&rg, 1)?;
        let yr =
            ops::ln_modulate(x.as_tensor(), &et.narrow(2, 3, 1)?.squeeze(2)?, &et.narrow(2, 4, 1)?.squeeze(2)?, 1e-6)?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row {
            what: "LN-modulate f32, groups of 300/77/1000 tokens: de".into(),
            err: rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            tol: 1e-4,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        let yv = Var::from_tensor(&randn(&mut rng, &[1, lg, dg], dev, DType::F32)?)?;
        let o = x.as_tensor().apply_op3(yv.as_tensor(), e.as_tensor(), Gated { ig: 2, seq: lg, idx })?;
        let g = (&o * &r)?.sum_all()?.backward()?;
        let or = ops::gated_residual(x.as_tensor(), yv.as_tensor(), &et.narrow(2, 2, 1)?.squeeze(2)?)?;
        let gr = (&or * &r)?.sum_all()?.backward()?;
        rows.push(Row {
            what: "gated residual f32, groups of 300/77/1000 tokens: de".into(),
            err: rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        let yv = Var::from_tensor(&randn(&mut rng, &[b, l, dm], dev, DType::F32)?)?;
        let o = x.as_tensor().apply_op3(yv.as_tensor(), e.as_tensor(), Gated { ig: 2, seq: l, idx: idx.clone() })?;
        let g = (&o * &r)?.sum_all()?.backward()?;
        let et = etok(e.as_tensor())?;
        let or = ops::gated_residual(x.as_tensor(), yv.as_tensor(), &et.narrow(2, 2, 1)?.squeeze(2)?)?;
        let gr = (&or * &r)?.sum_all()?.backward()?;
        rows.push(Row {
            what: "gated residual f32: out".into(),
            err: rel(&o, &or)?,
            tol: 1e-6,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "gated residual f32: dy".into(),
            err: rel(g.get(yv.as_tensor()).unwrap(), gr.get(yv.as_tensor()).unwrap())?,
            tol: 1e-6,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "gated residual f32: de".into(),
            err: rel(g.get(e.as_tensor()).unwrap(), gr.get(e.as_tensor()).unwrap())?,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        let (heads, dh) = (4usize, dm / 4);
        let w = Var::from_tensor(&randn(&mut rng, &[dm], dev, DType::F32)?.affine(0.2, 1.0)?)?;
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
            rows.push(Row {
                what: format!("{tag} f32: out"),
                err: rel(&y, &yr)?,
                tol: 1e-5,
                fused_ms: 0.0,
                composite_ms: 0.0,
            });
            rows.push(Row {
                what: format!("{tag} f32: dx"),
                err: rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
                tol: 1e-4,
                fused_ms: 0.0,
                composite_ms: 0.0,
            });
            rows.push(Row {
                what: format!("{tag} f32: dw"),
                err: rel(g.get(w.as_tensor()).unwrap(), gr.get(w.as_tensor()).unwrap())?,
                tol: 1e-4,
                fused_ms: 0.0,
                composite_ms: 0.0,
            });
        }
    }
    {
        let y = x.as_tensor().apply_op1(Gelu)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let yr = x.as_tensor().gelu()?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row {
            what: "GELU f32: out".into(),
            err: rel(&y, &yr)?,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "GELU f32: dx".into(),
            err: rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            tol: 1e-4,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }

    {
        // LN with affine (cross-attention norm) through the one-group LN-modulate kernel
        let wv = Var::from_tensor(&randn(&mut rng, &[dm], dev, DType::F32)?.affine(0.3, 1.0)?)?;
        let bv = Var::from_tensor(&randn(&mut rng, &[dm], dev, DType::F32)?)?;
        let y = ops::layer_norm_affine(x.as_tensor(), wv.as_tensor(), bv.as_tensor(), 1e-6)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let yr = {
            let xn = ops::layer_norm(x.as_tensor(), 1e-6)?;
            xn.broadcast_mul(wv.as_tensor())?.broadcast_add(bv.as_tensor())?
        };
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row {
            what: "LN affine f32: out".into(),
            err: rel(&y, &yr)?,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "LN affine f32: dx".into(),
            err: rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            tol: 1e-4,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "LN affine f32: dw".into(),
            err: rel(g.get(wv.as_tensor()).unwrap(), gr.get(wv.as_tensor()).unwrap())?,
            tol: 1e-4,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "LN affine f32: db".into(),
            err: rel(g.get(bv.as_tensor()).unwrap(), gr.get(bv.as_tensor()).unwrap())?,
            tol: 1e-4,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        // fused AdamW vs the composite update, 3 steps
        let n = 100_003;
        let cfg = nf_worker_optim_cfg();
        let p0 = randn(&mut rng, &[n], dev, DType::F32)?;
        let mut fused = crate::optim::AdamW::new(&cfg, p0.clone())?;
        let mut comp = crate::optim::AdamW::new(&cfg, p0.to_device(&Device::Cpu)?)?;
        for i in 0..3 {
            let g = randn(&mut rng, &[n], dev, DType::F32)?;
            // the device steps bucket by bucket (offsets into the packed state), as the trainer does
            let k = n / 3 + 1;
            fused.step_parts(&[(0, g.narrow(0, 0, k)?), (k, g.narrow(0, k, n - k)?)], 0.7, 1e-3 * (i + 1) as f64)?;
            comp.step(&g.to_device(&Device::Cpu)?, 0.7, 1e-3 * (i + 1) as f64)?;
        }
        rows.push(Row {
            what: "AdamW fused f32: master".into(),
            err: rel(&fused.master.to_device(&Device::Cpu)?, &comp.master)?,
            tol: 1e-6,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "AdamW fused f32: exp_avg_sq".into(),
            err: rel(&fused.v.to_device(&Device::Cpu)?, &comp.v)?,
            tol: 1e-6,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        // the Linear's bias add: rows of 300 (not a multiple of the block), 1001 rows (> one chunk of the bias gradient)
        let x = Var::from_tensor(&randn(&mut rng, &[1001, 300], dev, DType::F32)?)?;
        let bv = Var::from_tensor(&randn(&mut rng, &[300], dev, DType::F32)?)?;
        let r = randn(&mut rng, &[1001, 300], dev, DType::F32)?;
        let y = x.as_tensor().apply_op2(bv.as_tensor(), BiasAdd)?;
        let g = (&y * &r)?.sum_all()?.backward()?;
        let yr = x.as_tensor().broadcast_add(bv.as_tensor())?;
        let gr = (&yr * &r)?.sum_all()?.backward()?;
        rows.push(Row {
            what: "bias add f32: out".into(),
            err: rel(&y, &yr)?,
            tol: 1e-7,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "bias add f32: dx".into(),
            err: rel(g.get(x.as_tensor()).unwrap(), gr.get(x.as_tensor()).unwrap())?,
            tol: 1e-7,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "bias add f32: db".into(),
            err: rel(g.get(bv.as_tensor()).unwrap(), gr.get(bv.as_tensor()).unwrap())?,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        // the cuBLASLt Linear (bias in the epilogue) against the f32 composite, and run twice: the same bits
        let (n, k, m) = (1000, 320, 192);
        let x = Var::from_tensor(&randn(&mut rng, &[n, k], dev, DType::BF16)?)?;
        let w = Var::from_tensor(&(randn(&mut rng, &[m, k], dev, DType::F32)? * 0.05)?.to_dtype(DType::BF16)?)?;
        let bv = Var::from_tensor(&randn(&mut rng, &[m], dev, DType::BF16)?)?;
        let r = randn(&mut rng, &[n, m], dev, DType::F32)?;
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
        rows.push(Row {
            what: "Linear cuBLASLt bf16: out".into(),
            err: rel(&y, &yr)?,
            tol: 1e-2,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "Linear cuBLASLt bf16: twice, max |diff|".into(),
            err: d(&y2)?,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "Linear cuBLASLt bf16: dx".into(),
            err: rel(g.get(x.as_tensor()).unwrap(), gr.get(xr.as_tensor()).unwrap())?,
            tol: 1e-2,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "Linear cuBLASLt bf16: dW".into(),
            err: rel(g.get(w.as_tensor()).unwrap(), gr.get(wr.as_tensor()).unwrap())?,
            tol: 1e-2,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        rows.push(Row {
            what: "Linear cuBLASLt bf16: db".into(),
            err: rel(g.get(bv.as_tensor()).unwrap(), gr.get(br.as_tensor()).unwrap())?,
            tol: 1e-2,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        // a world of one steps from bf16 gradients as they are: the same bits as from their f32 copies
        let n = 70_001;
        let cfg = nf_worker_optim_cfg();
        let p0 = randn(&mut rng, &[n], dev, DType::F32)?;
        let mut from16 = crate::optim::AdamW::new(&cfg, p0.clone())?;
        let mut from32 = crate::optim::AdamW::new(&cfg, p0)?;
        for i in 0..2 {
            let g = randn(&mut rng, &[n], dev, DType::BF16)?;
            let k = n / 2;
            let lr = 1e-3 * (i + 1) as f64;
            from16.step_parts(&[(0, g.narrow(0, 0, k)?), (k, g.narrow(0, k, n - k)?)], 0.7, lr)?;
            from32.step(&g.to_dtype(DType::F32)?, 0.7, lr)?;
        }
        let diff = (&from16.master - &from32.master)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        rows.push(Row {
            what: "AdamW from bf16 gradients = from f32 copies (max abs diff)".into(),
            err: diff,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    {
        // squared norms read in place (f32 and bf16, parts of several rows) vs f64 on the host
        let parts = [
            randn(&mut rng, &[(1 << 16) * 3 + 77], dev, DType::F32)?,
            randn(&mut rng, &[1000], dev, DType::BF16)?,
            randn(&mut rng, &[1 << 17], dev, DType::BF16)?,
        ];
        let want: f64 = parts
            .iter()
            .map(|p| p.to_dtype(DType::F64)?.sqr()?.sum_all()?.to_device(&Device::Cpu)?.to_scalar::<f64>())
            .sum::<candle_core::Result<f64>>()?;
        let got = crate::flat::sumsq_parts(&parts)?;
        rows.push(Row {
            what: "squared norm of f32 + bf16 parts (in-place rows)".into(),
            err: (got - want).abs() / want,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    for dt in [DType::BF16, DType::F32] {
        // master values into a parameter in place: the same values as to_dtype
        let src = randn(&mut rng, &[10_000], dev, DType::F32)?;
        let param = Tensor::zeros((40, 50), dt, dev)?;
        param.inplace_op2(&src.narrow(0, 3000, 2000)?, &nf_model::cuda::fused::CastInto)?;
        let want = src.narrow(0, 3000, 2000)?.reshape((40, 50))?.to_dtype(dt)?;
        let diff =
            (param.to_dtype(DType::F32)? - want.to_dtype(DType::F32)?)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        rows.push(Row {
            what: format!("master into a {dt:?} parameter in place (max abs diff)"),
            err: diff,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }
    multi_rows(&mut rng, dev, rows)?;
    bf16_rows(&mut rng, dev, rows)?;

    {
        // activation recomputation on the device: a tiny model's gradients, recomputed vs stored
        let cfg = nf_model::ModelConfig::tiny();
        let model = nf_model::WanModel::init(&cfg, 5, DType::F32, dev).map_err(candle_core::Error::wrap)?;
        let batch = crate::bench::synthetic_batch(&cfg, 2, 5, 4, 4, dev)?;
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
        rows.push(Row {
            what: "block recompute f32: every parameter's gradient".into(),
            err: rel(&grads(&ckpt)?, &grads(&plain)?)?,
            tol: 1e-5,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
    }

    // ---- timings at the small preset's shapes: B=2, L=2176, D=1024, H=16 (fwd+bwd)
    let (b, fr, hw, apf, dmod, h) = (2usize, 8usize, 120usize, 16usize, 1024usize, 16usize);
    let layout = SequenceLayout { frames: fr, video_per_frame: hw, actions_per_frame: apf };
    let l = layout.len();
    let tags = layout.tags(2);
    let codes: Vec<u32> = tags.iter().map(|t| (t.block as u32) * 2 + t.noisy as u32).collect();
    let tq = Tensor::from_vec(codes, l, dev)?;
    let fmask = FlashMask { q_tags: tq.clone(), k_tags: tq, window: 64 };
    let additive = BlockMask::from_tags(&tags, &tags, 64).additive(dev)?;
    let q = Var::from_tensor(&randn(&mut rng, &[b, l, h, dmod / h], dev, bf)?)?;
    let k = Var::from_tensor(&randn(&mut rng, &[b, l, h, dmod / h], dev, bf)?)?;
    let v = Var::from_tensor(&randn(&mut rng, &[b, l, h, dmod / h], dev, bf)?)?;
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
    let runs: Vec<usize> = (0..2 * fr).map(|_| hw).chain((0..2 * fr).map(|_| apf)).collect();
    let (idx, rg) = groups(&runs, dev)?;
    let x = Var::from_tensor(&randn(&mut rng, &[b, l, dmod], dev, bf)?)?;
    let e = Var::from_tensor(&randn(&mut rng, &[b, runs.len(), 6, dmod], dev, DType::F32)?)?;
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
        let x5 = Var::from_tensor(&randn(&mut rng, &[1, l, d5], dev, bf)?)?;
        let w5 = Var::from_tensor(&randn(&mut rng, &[d5], dev, DType::F32)?.affine(0.2, 1.0)?.to_dtype(bf)?)?;
        let rope5 = nf_model::layers::RopeTable::new(&pos, dh5, 1e4, dev)?;
        let dy5 = randn(&mut rng, &[1, l, d5], dev, bf)?;
        let y5 = x5
            .as_tensor()
            .apply_op2(w5.as_tensor(), RmsRope::new(1e-6, dh5, l, Some((rope5.cos.clone(), rope5.sin.clone()))))?;
        let dw = || -> candle_core::Result<Tensor> {
            let g = (y5.to_dtype(DType::F32)? * dy5.to_dtype(DType::F32)?)?.sum_all()?.backward()?;
            g.get(w5.as_tensor()).cloned().ok_or_else(|| candle_core::Error::Msg("no dw".into()))
        };
        let (a, b2) = (dw()?.to_dtype(DType::F32)?, dw()?.to_dtype(DType::F32)?);
        let diff = (&a - &b2)?.abs()?.max_all()?.to_scalar::<f32>()? as f64;
        rows.push(Row {
            what: format!("RMSNorm+RoPE bf16 (1, {l}, {d5}): dw twice, max |diff|"),
            err: diff,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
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
    let xf = Var::from_tensor(&randn(&mut rng, &[b, l, 4 * dmod], dev, bf)?)?;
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
        let y = Var::from_tensor(&randn(&mut rng, &[2 * l, 4096], dev, bf)?)?;
        let bb = Var::from_tensor(&randn(&mut rng, &[4096], dev, bf)?)?;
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
        let x = Var::from_tensor(&randn(&mut rng, &[2 * l, dmod], dev, bf)?)?;
        let w = Var::from_tensor(&(randn(&mut rng, &[4096, dmod], dev, DType::F32)? * 0.03)?.to_dtype(bf)?)?;
        let bb = Var::from_tensor(&randn(&mut rng, &[4096], dev, bf)?)?;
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
    pool_rows(dev, rows)?;
    multi_timing_rows(&mut rng, dev, rows)?;
    let _ = D::Minus1;
    Ok(())
}

/// The tensor-op AdamW update (what runs without the fused kernel), for timing.
struct CompositeAdamW(crate::optim::AdamW);

impl CompositeAdamW {
    fn step(&mut self, g: &Tensor) -> candle_core::Result<()> {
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
/// parts of odd sizes with an empty one; then both timed over 600 parts of
/// 600k values (the small preset's count of parameter tensors).
fn multi_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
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
    let sizes = [70_001usize, 0, 1, 300, 1 << 16, (1 << 17) + 3, 5];
    let n: usize = sizes.iter().sum();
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
        rows.push(Row {
            what: format!("AdamW multi-tensor = per part, {dt:?} gradients, 7 parts (max abs diff)"),
            err: diff,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        let parts: Vec<Tensor> = cut(&grads[0])?.into_iter().map(|(_, g)| g).collect();
        let diff = run_both(&mut |_| Tensor::new(&[crate::flat::sumsq_parts(&parts)?], &Device::Cpu))?;
        rows.push(Row {
            what: format!("squared norm multi-tensor = per part, {dt:?}, 7 parts (abs diff)"),
            err: diff,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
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
        rows.push(Row {
            what: format!("master into {dt:?} parameters, multi-tensor = to_dtype (max abs diff)"),
            err: maxdiff(&got, &p0.to_dtype(dt)?.to_dtype(DType::F32)?)?,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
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
            rows.push(Row { what: format!("AdamW multi-tensor writing {pdt:?} parameters = AdamW, then the cast ({dt:?} gradients; state and parameters, max abs diff)"), err: maxdiff(&a, &b)?, tol: 0.0, fused_ms: 0.0, composite_ms: 0.0 });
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
fn multi_timing_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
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
fn pool_rows(dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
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
            Row { what: what("allocated".into()), err: 0.0, tol: 0.0, fused_ms: 0.0, composite_ms: 0.0 }
        }
        Err(e) => Row {
            what: what(format!("failed: {}", e.to_string().lines().next().unwrap_or(""))),
            err: 1.0,
            tol: 0.0,
            fused_ms: 0.0,
            composite_ms: 0.0,
        },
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
fn bf16_rows(rng: &mut Rng, dev: &Device, rows: &mut Vec<Row>) -> candle_core::Result<()> {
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
        rows.push(Row {
            what: format!("{what} bf16 (8-wide): out"),
            err: rel(&y16, &y32)?,
            tol: 1e-2,
            fused_ms: 0.0,
            composite_ms: 0.0,
        });
        for (i, (a, c)) in inputs.iter().enumerate() {
            let (ga, gc) = (g16.get(a.as_tensor()), g32.get(c.as_tensor()));
            let (Some(ga), Some(gc)) = (ga, gc) else { candle_core::bail!("{what}: input {i} got no gradient") };
            rows.push(Row {
                what: format!("{what} bf16 (8-wide): d input {i}"),
                err: rel(ga, gc)?,
                tol: 1e-2,
                fused_ms: 0.0,
                composite_ms: 0.0,
            });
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
