//! Blocks whose parameters are gathered per use (`parallel.shard = "full"`
//! in the worker): a model view over shape-only placeholders and a
//! [`BlockGather`] trains exactly as the model holding its parameters —
//! the same loss, and the same gradient for every parameter of the main
//! model and every MCP depth (none missing, none zero), the blocks'
//! handed to `reduce` once each, right after their recomputed backward.

mod common;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use candle_core::{DType, Tensor, Var};
use common::*;
use nf_model::layers::WanBlock;
use nf_model::recompute::{BlockGather, GatheredBlock};
use nf_model::{ModelConfig, ParamBuilder, ParamStore, Recompute, WanModel};

/// An in-process gatherer: copies of one model's values, gradients kept by name.
struct Local {
    cfg: ModelConfig,
    values: HashMap<String, Tensor>,
    calls: Mutex<Vec<String>>,
    grads: Mutex<HashMap<String, Tensor>>,
}

impl BlockGather for Local {
    fn gather(&self, name: &str) -> candle_core::Result<GatheredBlock> {
        self.calls.lock().unwrap().push(format!("gather {name}"));
        let mut names: Vec<&String> = self.values.keys().filter(|k| k.starts_with(&format!("{name}."))).collect();
        names.sort();
        let mut map = HashMap::new();
        for n in &names {
            map.insert((*n).clone(), Var::from_tensor(&self.values[*n].copy()?)?.as_tensor().clone());
        }
        let params = names.iter().map(|n| map[*n].clone()).collect();
        let vb = ParamBuilder::load(&ParamStore::new(), map, DType::F32, &dev());
        let c = &self.cfg;
        let block = WanBlock::new(c.dim, c.ffn_dim, c.heads, c.eps, c.has_text(), &vb.pp(name))
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok(GatheredBlock { block, params })
    }
    fn prefetch(&self, name: &str) -> candle_core::Result<()> {
        self.calls.lock().unwrap().push(format!("prefetch {name}"));
        Ok(())
    }
    fn reduce(&self, name: &str, grads: Vec<Option<Tensor>>) -> candle_core::Result<()> {
        self.calls.lock().unwrap().push(format!("reduce {name}"));
        let mut names: Vec<&String> = self.values.keys().filter(|k| k.starts_with(&format!("{name}."))).collect();
        names.sort();
        let mut g = self.grads.lock().unwrap();
        for (n, t) in names.into_iter().zip(grads) {
            if let Some(t) = t {
                assert!(g.insert(n.clone(), t).is_none(), "{n}: reduced twice");
            }
        }
        Ok(())
    }
}

fn is_block(name: &str) -> bool {
    name.starts_with("blocks.") || name.starts_with("mcp_blocks.")
}

#[test]
fn gathered_blocks_give_every_parameter_the_held_models_gradient() {
    let cfg = ModelConfig::tiny();
    let held = model(&cfg, 1);
    let mut ocfg = nf_model::ObjectiveConfig::default();
    ocfg.mcp_loss_weights.truncate(cfg.mcp.depths);
    ocfg.recompute = Recompute::Blocks;
    let obj = nf_model::Objective::new(&ocfg);
    let b = batch(&cfg, 2, 5, 4, 4, 3); // F = 5, M = 1: every depth trained
    let dims = b.dims(&cfg).unwrap();
    let d = draws(&held, &obj, &dims, 0, 1, false);

    let losses = obj.forward_train(&held, &b, &d).unwrap();
    let want = losses.backward().unwrap();
    let want_total = scalar(&losses.total);

    // the view: the rest as variables over copies of the values, the blocks placeholders
    let values = held.params.tensors();
    let skeleton = WanModel::skeleton(&cfg, DType::F32, &dev()).unwrap();
    let mut tensors = HashMap::new();
    for (name, var) in skeleton.params.vars() {
        let t = if is_block(&name) {
            var.as_tensor().clone()
        } else {
            Var::from_tensor(&values[&name].copy().unwrap()).unwrap().as_tensor().clone()
        };
        tensors.insert(name, t);
    }
    let rest: Vec<(String, Tensor)> =
        tensors.iter().filter(|(n, _)| !is_block(n)).map(|(n, t)| (n.clone(), t.clone())).collect();
    let local = Arc::new(Local {
        cfg: cfg.clone(),
        values: values.clone(),
        calls: Mutex::new(vec![]),
        grads: Mutex::new(HashMap::new()),
    });
    let view = WanModel::view(&cfg, tensors, DType::F32, &dev(), local.clone()).unwrap();
    let losses = obj.forward_train(&view, &b, &d).unwrap();
    assert_eq!(scalar(&losses.total), want_total, "the same loss");
    let store = losses.backward().unwrap();
    let block_grads = local.grads.lock().unwrap();
    let (mut missing, mut zero) = (vec![], vec![]);
    for (name, var) in held.params.vars() {
        let w = want.get(var.as_tensor()).expect("the held model's gradient");
        let got = if is_block(&name) {
            block_grads.get(&name).cloned()
        } else {
            store.get(&rest.iter().find(|(n, _)| *n == name).unwrap().1).cloned()
        };
        let Some(g) = got else {
            missing.push(name);
            continue;
        };
        if g.abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap() == 0.0 {
            zero.push(name.clone());
        }
        assert_eq!(max_diff(&g, w), 0.0, "{name}: gathered vs held gradient");
    }
    assert!(missing.is_empty(), "no gradient through the gathered view: {missing:?}");
    assert!(zero.is_empty(), "all-zero gradient: {zero:?}");
    // each block: gathered for its forward, again for its backward, reduced once
    let calls = local.calls.lock().unwrap();
    let blocks = cfg.layers + cfg.mcp.depths * cfg.mcp.blocks_per_depth;
    let count = |what: &str| calls.iter().filter(|c| c.starts_with(what)).count();
    assert_eq!((count("gather "), count("reduce ")), (2 * blocks, blocks), "{calls:?}");
    // the next block prefetched in the forward, the previous in the backward
    let i = calls.iter().position(|c| c == "gather blocks.0").unwrap();
    assert_eq!(calls[i + 1], "prefetch blocks.1");
    let j = calls.iter().rposition(|c| c == "gather blocks.1").unwrap();
    assert_eq!(calls[j + 1], "prefetch blocks.0");
    assert!(calls.iter().rposition(|c| c == "reduce blocks.1") < calls.iter().rposition(|c| c == "gather blocks.0"));
}

#[test]
fn a_gathered_view_without_block_recompute_is_an_error_naming_the_setting() {
    let cfg = ModelConfig::tiny();
    let held = model(&cfg, 1);
    let obj = objective(&cfg); // recompute = none
    let local = Arc::new(Local {
        cfg: cfg.clone(),
        values: held.params.tensors(),
        calls: Mutex::new(vec![]),
        grads: Mutex::new(HashMap::new()),
    });
    let skeleton = WanModel::skeleton(&cfg, DType::F32, &dev()).unwrap();
    let tensors = skeleton.params.vars().into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    let view = WanModel::view(&cfg, tensors, DType::F32, &dev(), local).unwrap();
    let b = batch(&cfg, 1, 5, 4, 4, 3);
    let d = draws(&view, &obj, &b.dims(&cfg).unwrap(), 0, 1, false);
    let e = obj.forward_train(&view, &b, &d).unwrap_err().to_string();
    assert!(e.contains("objective.recompute = \"blocks\""), "{e}");
    // and with only every second block recomputed
    let mut oc = obj.cfg.clone();
    (oc.recompute, oc.recompute_every) = (nf_model::Recompute::Blocks, 2);
    let e = nf_model::Objective::new(&oc).forward_train(&view, &b, &d).unwrap_err().to_string();
    assert!(e.contains("recomputes every block: objective.recompute_every = 2"), "{e}");
}
