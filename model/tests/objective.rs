//! The objective end to end on the tiny preset: gradients reach every
//! parameter, MCP-off equals the baseline, padded frames are excluded,
//! determinism and sample-split invariance, and a short overfit.

mod common;

use candle_core::Tensor;
use candle_nn::optim::{AdamW, Optimizer, ParamsAdamW};
use common::*;
use nf_model::{ModelConfig, StepDraws};

#[test]
fn every_parameter_of_main_model_and_every_mcp_depth_gets_a_gradient() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 1);
    let obj = objective(&cfg);
    // F = 5, M = 1: depth k has 5 − k ≥ 2 valid frames, so each depth is trained.
    let b = batch(&cfg, 2, 5, 4, 4, 3);
    let dims = b.dims(&cfg).unwrap();
    for history in [false, true] {
        let d = draws(&m, &obj, &dims, 0, 1, history);
        let losses = obj.forward_train(&m, &b, &d).unwrap();
        let grads = losses.backward().unwrap();
        let mut missing = vec![];
        let mut zero = vec![];
        for (name, var) in m.params.vars() {
            match grads.get(var.as_tensor()) {
                None => missing.push(name),
                Some(g) => {
                    let v = g.flatten_all().unwrap().to_vec1::<f32>().unwrap();
                    assert!(v.iter().all(|x| x.is_finite()), "non-finite gradient for {name}");
                    if v.iter().all(|&x| x == 0.0) {
                        zero.push(name);
                    }
                }
            }
        }
        assert!(missing.is_empty(), "no gradient (history={history}): {missing:?}");
        assert!(zero.is_empty(), "all-zero gradient (history={history}): {zero:?}");
        // the MCP parameters are really present
        assert!(m.params.names().iter().any(|n| n.starts_with("mcp_blocks.2.0.")));
    }
}

#[test]
fn mcp_blocks_start_as_copies_of_the_last_backbone_blocks() {
    let mut cfg = ModelConfig::tiny();
    cfg.mcp.blocks_per_depth = 2;
    let m = model(&cfg, 4);
    let t = m.params.tensors();
    for k in 0..3 {
        for j in 0..2 {
            let src = &t[&format!("blocks.{}.attn1.to_q.weight", 2 + j)];
            let dst = &t[&format!("mcp_blocks.{k}.{j}.attn1.to_q.weight")];
            let d = scalar(&(src - dst).unwrap().abs().unwrap().sum_all().unwrap());
            assert_eq!(d, 0.0, "mcp_blocks.{k}.{j} differs from blocks.{}", 2 + j);
        }
    }
    let mut fresh = cfg.clone();
    fresh.mcp.init_from_backbone = false;
    let t = model(&fresh, 4).params.tensors();
    let d = scalar(
        &(&t["blocks.2.attn1.to_q.weight"] - &t["mcp_blocks.0.0.attn1.to_q.weight"])
            .unwrap()
            .abs()
            .unwrap()
            .sum_all()
            .unwrap(),
    );
    assert!(d > 0.0);
}

#[test]
fn with_mcp_disabled_the_objective_equals_the_baseline() {
    let cfg = ModelConfig::tiny();
    let mut base_cfg = cfg.clone();
    base_cfg.mcp.depths = 0;
    // Name-keyed init: the baseline's parameters equal the MCP model's main parameters.
    let with = model(&cfg, 9);
    let without = model(&base_cfg, 9);
    let obj = objective(&cfg);
    let obj0 = objective(&base_cfg);
    let b = batch(&cfg, 2, 6, 4, 4, 5);
    let dims = b.dims(&cfg).unwrap();
    for history in [false, true] {
        let d = draws(&with, &obj, &dims, 3, 2, history);
        let l = obj.forward_train(&with, &b, &d).unwrap().values().unwrap();
        let d0 = StepDraws { mcp: vec![], ..d.clone() };
        let l0 = obj0.forward_train(&without, &b, &d0).unwrap().values().unwrap();
        assert_eq!(l.video, l0.video);
        assert_eq!(l.action, l0.action);
        assert!(l0.mcp.is_empty());
        assert!((l0.total - (l0.video + l0.action.unwrap())).abs() < 1e-6 * l0.total);
        let weighted: f64 = l.mcp.iter().zip([0.5, 0.2, 0.1]).map(|(x, w)| x * w).sum();
        assert!((l.total - (l.video + l.action.unwrap() + weighted)).abs() < 1e-6, "{l:?}");
    }
}

#[test]
fn padded_frames_do_not_change_the_mcp_loss() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 2);
    let obj = objective(&cfg);
    let b = batch(&cfg, 1, 4, 4, 4, 8);
    let dims = b.dims(&cfg).unwrap();
    // M = 1: depth k has 4 − k valid frames; the last k are padding.
    let d = draws(&m, &obj, &dims, 1, 1, false);
    let base = obj.forward_train(&m, &b, &d).unwrap().values().unwrap();
    // Change the noise and timestep of every padded frame of every depth.
    let mut d2 = d.clone();
    for (k, nd) in d2.mcp.iter_mut().enumerate() {
        let depth = k + 1;
        let n = nd.noise.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (c, f, hw) = (4, 4, 16);
        let mut n2 = n.clone();
        for ch in 0..c {
            for fr in (f - depth)..f {
                for i in 0..hw {
                    n2[(ch * f + fr) * hw + i] = 3.0 + n[(ch * f + fr) * hw + i];
                }
            }
        }
        nd.noise = Tensor::from_vec(n2, nd.noise.dims(), &dev()).unwrap();
        for fr in (f - depth)..f {
            nd.ids[fr] = (nd.ids[fr] + 377) % 1000;
        }
    }
    let changed = obj.forward_train(&m, &b, &d2).unwrap().values().unwrap();
    assert_eq!(base.mcp, changed.mcp, "MCP loss must ignore padded frames");
    assert_eq!(base.video, changed.video);
    // ...while changing a valid frame does change it.
    let mut d3 = d.clone();
    d3.mcp[0].ids[0] = (d3.mcp[0].ids[0] + 500) % 1000;
    let valid_changed = obj.forward_train(&m, &b, &d3).unwrap().values().unwrap();
    assert_ne!(base.mcp[0], valid_changed.mcp[0]);
}

#[test]
fn a_depth_with_only_padded_frames_contributes_zero() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 2);
    let obj = objective(&cfg);
    let b = batch(&cfg, 1, 4, 4, 4, 8);
    let dims = b.dims(&cfg).unwrap();
    // M = 2, F = 4: depth 1 has 2 valid frames, depths 2 and 3 none.
    let d = draws(&m, &obj, &dims, 1, 2, false);
    let l = obj.forward_train(&m, &b, &d).unwrap().values().unwrap();
    assert!(l.mcp[0] > 0.0 && l.mcp[0].is_finite());
    assert_eq!(&l.mcp[1..], &[0.0, 0.0]);
    assert!(l.total.is_finite());
}

#[test]
fn same_seed_same_losses_bit_for_bit() {
    let cfg = ModelConfig::tiny();
    let b = batch(&cfg, 2, 5, 4, 4, 1);
    let dims = b.dims(&cfg).unwrap();
    let run = || {
        let m = model(&cfg, 5);
        let obj = objective(&cfg);
        let d = obj.sample_draws(&m, &dims, 11, 4, 0).unwrap();
        obj.forward_train(&m, &b, &d).unwrap().values().unwrap()
    };
    assert_eq!(run(), run());
}

#[test]
fn splitting_the_batch_across_ranks_gives_the_same_loss_and_gradients() {
    // World size 1 with batch 2 vs two "ranks" with batch 1 each: the draws of
    // a sample depend on its global index, so the mean of the halves equals
    // the whole (what DDP averaging relies on).
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 6);
    let obj = objective(&cfg);
    let b = batch(&cfg, 2, 5, 4, 4, 2);
    let dims = b.dims(&cfg).unwrap();
    // M = 1 so that every depth has valid frames (and every parameter a gradient)
    let mut whole = obj.sample_draws(&m, &dims, 3, 2, 0).unwrap();
    whole.chunk_size = 1;
    let lw = obj.forward_train(&m, &b, &whole).unwrap();
    let gw = lw.backward().unwrap();
    let mut halves = vec![];
    let mut grads = vec![];
    for r in 0..2 {
        let br = b.narrow(r, 1).unwrap();
        let mut dr = obj.sample_draws(&m, &br.dims(&cfg).unwrap(), 3, 2, r as u64).unwrap();
        dr.chunk_size = 1;
        let l = obj.forward_train(&m, &br, &dr).unwrap();
        grads.push(l.backward().unwrap());
        halves.push(l.values().unwrap());
    }
    let lw = lw.values().unwrap();
    assert!((lw.total - (halves[0].total + halves[1].total) / 2.0).abs() < 1e-5, "{lw:?} {halves:?}");
    for (k, v) in lw.mcp.iter().enumerate() {
        assert!((v - (halves[0].mcp[k] + halves[1].mcp[k]) / 2.0).abs() < 1e-5);
    }
    let mut worst = 0f32;
    for (name, var) in m.params.vars() {
        let g = gw.get(var.as_tensor()).unwrap();
        let avg =
            ((grads[0].get(var.as_tensor()).unwrap() + grads[1].get(var.as_tensor()).unwrap()).unwrap() / 2.0).unwrap();
        let diff = (g - &avg).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        let scale = g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap().max(1e-6);
        worst = worst.max(diff / scale);
        assert!(diff / scale < 1e-4, "{name}: rel diff {}", diff / scale);
    }
    eprintln!("worst relative gradient difference: {worst:e}");
}

#[test]
fn overfitting_one_tiny_batch_lowers_every_loss_term() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 7);
    let obj = objective(&cfg);
    let b = batch(&cfg, 2, 5, 4, 4, 4);
    let dims = b.dims(&cfg).unwrap();
    let d = draws(&m, &obj, &dims, 0, 1, false);
    let vars: Vec<_> = m.params.vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = AdamW::new(vars, ParamsAdamW { lr: 3e-3, weight_decay: 0.0, ..Default::default() }).unwrap();
    let first = obj.forward_train(&m, &b, &d).unwrap().values().unwrap();
    let mut last = first.clone();
    for _ in 0..50 {
        let l = obj.forward_train(&m, &b, &d).unwrap();
        opt.backward_step(&l.total).unwrap();
        last = l.values().unwrap();
    }
    let last = obj.forward_train(&m, &b, &d).unwrap().values().unwrap_or(last);
    eprintln!("first {first:?}\nlast  {last:?}");
    assert!(last.video < 0.7 * first.video, "video {} -> {}", first.video, last.video);
    assert!(last.action.unwrap() < 0.7 * first.action.unwrap());
    for k in 0..3 {
        assert!(last.mcp[k] < 0.7 * first.mcp[k], "mcp {k}: {} -> {}", first.mcp[k], last.mcp[k]);
    }
    assert!(last.total < 0.7 * first.total);
}

/// Every block recomputed, and every second and third one
/// (`objective.recompute_every`): the same losses, the same gradients
/// within float tolerance, and none missing.
#[test]
fn recomputed_blocks_give_the_stored_activation_losses_and_gradients() {
    let cfg = ModelConfig::tiny(); // text and actions on, 3 MCP depths
    let m = model(&cfg, 4);
    let plain = objective(&cfg);
    let b = batch(&cfg, 2, 5, 4, 4, 9);
    let dims = b.dims(&cfg).unwrap();
    for (every, history) in [(1, false), (1, true), (2, true), (3, false)] {
        let mut oc = plain.cfg.clone();
        oc.recompute = nf_model::Recompute::Blocks;
        oc.recompute_every = every;
        let ckpt = nf_model::Objective::new(&oc);
        let d = draws(&m, &plain, &dims, 3, 1, history);
        let (lp, lc) = (plain.forward_train(&m, &b, &d).unwrap(), ckpt.forward_train(&m, &b, &d).unwrap());
        assert_eq!(lp.values().unwrap(), lc.values().unwrap(), "the forward is the same computation");
        let (gp, gc) = (lp.backward().unwrap(), lc.backward().unwrap());
        let mut worst = (0.0f64, String::new());
        for (name, var) in m.params.vars() {
            let (a, c) = (gp.get(var.as_tensor()), gc.get(var.as_tensor()));
            let (Some(a), Some(c)) = (a, c) else {
                panic!("{name}: gradient present with stored activations {}, recomputed {}", a.is_some(), c.is_some());
            };
            let d = scalar(&(a - c).unwrap().abs().unwrap().max_all().unwrap());
            let s = scalar(&a.abs().unwrap().max_all().unwrap()).max(1e-6);
            if d / s > worst.0 {
                worst = (d / s, name);
            }
        }
        assert!(
            worst.0 < 1e-5,
            "every {every}, history={history}: worst relative gradient gap {:.2e} at {}",
            worst.0,
            worst.1
        );
    }
}

/// `recompute_every = n` recomputes blocks 0, n, 2n, … of each stack: the
/// recompute store holds the gradients of fewer blocks' parameters than
/// with every block, and more than none; without `recompute = "blocks"`, or
/// at 0, the config is refused naming the field.
#[test]
fn recompute_every_recomputes_only_every_nth_block() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 4);
    let b = batch(&cfg, 2, 5, 4, 4, 9);
    let dims = b.dims(&cfg).unwrap();
    let kept = |every: usize| {
        let mut oc = objective(&cfg).cfg.clone();
        oc.recompute = nf_model::Recompute::Blocks;
        oc.recompute_every = every;
        let o = nf_model::Objective::new(&oc);
        let d = draws(&m, &o, &dims, 3, 1, false);
        let l = o.forward_train(&m, &b, &d).unwrap();
        let _outer = l.total.backward_release().unwrap();
        l.recomputed.as_ref().expect("recompute on").len()
    };
    let (all, half) = (kept(1), kept(2));
    assert!(half > 0 && half < all, "every 2nd block: {half} gradients held, every block: {all}");
    let huge = kept(1000); // only block 0 of each stack
    assert!(huge > 0 && huge < half, "only the first blocks: {huge}, every 2nd: {half}");
    for (recompute, every, want) in [
        (nf_model::Recompute::None, 2, "recompute_every = 2 needs recompute = \"blocks\""),
        (nf_model::Recompute::Blocks, 0, "recompute_every must be at least 1"),
    ] {
        let mut oc = objective(&cfg).cfg.clone();
        (oc.recompute, oc.recompute_every) = (recompute, every);
        let e = oc.validate(&cfg).unwrap_err().to_string();
        assert!(e.contains(want), "{e}");
    }
}

/// The inner backward of a recomputed block leaves only parameter
/// gradients behind (the released backward removes each activation's
/// gradient as it goes), so the recompute store holds no activation-sized
/// tensor until the outer backward ends.
#[test]
fn recomputation_keeps_only_parameter_gradients() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 4);
    let mut oc = objective(&cfg).cfg.clone();
    oc.recompute = nf_model::Recompute::Blocks;
    let ckpt = nf_model::Objective::new(&oc);
    let b = batch(&cfg, 2, 5, 4, 4, 9);
    let dims = b.dims(&cfg).unwrap();
    let d = draws(&m, &ckpt, &dims, 3, 1, false);
    let l = ckpt.forward_train(&m, &b, &d).unwrap();
    let _outer = l.total.backward_release().unwrap(); // the outer backward alone: the store is not merged yet
    let kept = l.recomputed.as_ref().expect("recompute on").len();
    let block_params = m.params.names().iter().filter(|n| n.contains("blocks.")).count();
    assert!(kept > 0 && kept <= block_params, "{kept} gradients kept, {block_params} block parameters");
}

/// `Losses::backward` releases the graph as it goes (vendored candle's
/// `backward_release`): the same gradients as the stock backward, bit for
/// bit; the loss terms' ops are dropped (only the caller's handle is left
/// on them, where the stock backward leaves the graph holding them until
/// the losses go); the values stay readable; a second backward is an error.
#[test]
fn the_released_backward_gives_the_same_gradients_frees_the_graph_and_refuses_a_second_pass() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 3);
    let obj = objective(&cfg);
    let b = batch(&cfg, 2, 5, 4, 4, 7);
    let dims = b.dims(&cfg).unwrap();
    let d = draws(&m, &obj, &dims, 0, 2, true);
    let stock = obj.forward_train(&m, &b, &d).unwrap();
    let released = obj.forward_train(&m, &b, &d).unwrap();
    let g_stock = stock.total.backward().unwrap();
    let g_rel = released.backward().unwrap();
    let mut compared = 0;
    for (name, var) in m.params.vars() {
        // (a depth with no valid frame at this chunk size has no gradient in either)
        let (a, r) = match (g_stock.get(var.as_tensor()), g_rel.get(var.as_tensor())) {
            (Some(a), Some(r)) => (a, r),
            (None, None) => continue,
            (a, r) => panic!("{name}: stock gradient {}, released {}", a.is_some(), r.is_some()),
        };
        compared += 1;
        let (a, r) =
            (a.flatten_all().unwrap().to_vec1::<f32>().unwrap(), r.flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert!(a.iter().zip(&r).all(|(x, y)| x.to_bits() == y.to_bits()), "{name}: gradients differ");
    }
    assert!(compared > m.params.vars().len() / 2, "only {compared} parameters had gradients");
    // the video loss is an input of the total's op: the stock graph still holds it
    assert!(stock.video.handle_count() >= 2, "stock: {}", stock.video.handle_count());
    assert_eq!(released.video.handle_count(), 1, "released: the graph still holds the video loss");
    assert_eq!(released.values().unwrap(), stock.values().unwrap());
    let again = released.backward().expect_err("a second backward through a released graph must fail").to_string();
    assert!(again.contains("backward_release"), "{again}");
}

/// `Losses::backward_with` reports each parameter once, as soon as its
/// gradient is final, and the gradient it reports is the one `backward`
/// gives, bit for bit, with stored activations and with recomputed blocks
/// (whose parameters the outer graph does not see: `hidden_vars`). Each
/// report takes its gradient out of the store, as a data-parallel trainer
/// does, so a gradient that were still to change would miss the rest.
#[test]
fn final_gradients_are_reported_once_each_as_backward_computes_them() {
    let cfg = ModelConfig::tiny();
    let m = model(&cfg, 5);
    let b = batch(&cfg, 2, 5, 4, 4, 11);
    let dims = b.dims(&cfg).unwrap();
    for recompute in [nf_model::Recompute::None, nf_model::Recompute::Blocks] {
        let mut oc = objective(&cfg).cfg.clone();
        oc.recompute = recompute;
        let obj = nf_model::Objective::new(&oc);
        let d = draws(&m, &obj, &dims, 2, 1, true);
        let reference = obj.forward_train(&m, &b, &d).unwrap().backward().unwrap();
        let losses = obj.forward_train(&m, &b, &d).unwrap();
        let mut reported: Vec<(candle_core::TensorId, Option<Tensor>)> = vec![];
        let left = losses
            .backward_with(&mut |id, g| {
                reported.push((id, g.remove_id(id)));
                Ok(())
            })
            .unwrap();
        let mut seen = std::collections::HashSet::new();
        assert!(reported.iter().all(|(id, _)| seen.insert(*id)), "{recompute:?}: a variable was reported twice");
        let at_report: std::collections::HashMap<_, _> = reported.into_iter().collect();
        let mut compared = 0;
        for (name, var) in m.params.vars() {
            let id = var.as_tensor().id();
            assert!(left.get_id(id).is_none(), "{recompute:?} {name}: a gradient was left unreported");
            match (reference.get_id(id), at_report.get(&id).cloned().flatten()) {
                (None, None) => {}
                (Some(r), Some(g)) => {
                    let (r, g) = (
                        r.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                        g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                    );
                    assert!(
                        r.iter().zip(&g).all(|(x, y)| x.to_bits() == y.to_bits()),
                        "{recompute:?} {name}: gradients differ"
                    );
                    compared += 1;
                }
                (r, g) => {
                    panic!("{recompute:?} {name}: gradient by backward {}, as reported {}", r.is_some(), g.is_some())
                }
            }
        }
        assert!(compared > m.params.vars().len() / 2, "{recompute:?}: only {compared} gradients compared");
    }
}
