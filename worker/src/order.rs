//! The order of the flat parameter space: reverse execution order, the
//! order in which the backward makes gradients final (as PyTorch DDP
//! assigns its buckets), derived from parameter names alone.
//!
//! A gradient bucket is a contiguous run of the flat space, and with
//! `parallel.overlap` it is reduced once its last gradient is final. In
//! sorted-name order a bucket mixed parameters the backward finishes early
//! and late (`blocks.1`, `blocks.10`..`blocks.19`, `blocks.2`; the
//! embeddings, final last, beside `blocks.*` and the head), so most buckets
//! completed only when the backward reached the first blocks. In backward
//! order bucket 0 is final first, then bucket 1, and so on.
//!
//! The order the vendored backward reports (`Losses::backward_with`,
//! checked by `tests::the_static_order_is_the_order_the_backward_reports`
//! on the tiny preset at 12 layers, stored and recomputed activations):
//!
//! ```text
//! 0  mcp_blocks.{K-1}.{J-1} .. mcp_blocks.{K-1}.0, mcp_input_projections.{K-1}, .. depth 0   the MCP chain, last depth first
//! 1  mcp_hidden_fuser.{last} .. mcp_hidden_fuser.0                                           the fusion MLP (Eq. 5)
//! 2  action_proj_out, proj_out, scale_shift_table, and any other root parameter               the head
//! 3  blocks.{L-1} .. blocks.0                                                                 the main blocks, last first
//! 4  condition_embedder.text_embedder                                                         the text projection every block reads
//! 5  condition_embedder_action, condition_embedder (time embedders)                           the modulation every block reads
//! 6  action_embedder, patch_embedding_mlp                                                     the input embeddings
//! ```
//!
//! Within one unit (a block, a module) parameters stay in sorted-name
//! order: a unit's gradients become final together, within one block's
//! backward. The order is a pure function of the names, so it is the same
//! on every rank (the collectives, NCCL's above all, need every rank to
//! reduce the same buckets in the same order) and on every run.
//!
//! Parameters are still created, initialised and listed in sorted-name
//! order ([`nf_model::ParamStore`]); only their place in the flat space —
//! the optimizer state's layout, the buckets and the `shard` chunks —
//! follows this order. Optimizer files record it (`order` in their
//! metadata; none: [`FlatOrder::SortedName`], the layout before this
//! order), and a checkpoint in another order is converted by name on
//! resume ([`crate::checkpoint::load_optimizer`]).

use serde::{Deserialize, Serialize};

/// How the parameters are laid out in the flat space.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FlatOrder {
    /// Sorted by name: the layout of checkpoints written before the flat
    /// space followed the backward (their optimizer files name no order).
    SortedName,
    /// Reverse execution order ([`backward_key`]): the trainer's layout.
    #[default]
    Backward,
}

impl FlatOrder {
    /// The spelling in optimizer files' metadata.
    pub fn name(self) -> &'static str {
        match self {
            FlatOrder::SortedName => "sorted_name",
            FlatOrder::Backward => "backward",
        }
    }

    /// The order an optimizer file's `order` metadata names; none (a file
    /// written before the key existed) is [`FlatOrder::SortedName`].
    pub fn from_meta(v: Option<&str>) -> Result<Self, String> {
        match v {
            None | Some("sorted_name") => Ok(FlatOrder::SortedName),
            Some("backward") => Ok(FlatOrder::Backward),
            Some(other) => Err(format!("unknown flat parameter order {other:?} (known: sorted_name, backward)")),
        }
    }
}

/// Where a parameter goes in backward order: its unit's place (the table
/// of the module docs; smaller is final sooner), then its name.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub struct BackwardKey {
    /// The unit: (group, then positions within it, larger indices first).
    pub unit: (u8, usize, u8, usize),
    pub name: String,
}

/// The `i` of `prefix{i}.` at the start of `name`, with what follows.
fn index_after<'a>(name: &'a str, prefix: &str) -> Option<(usize, &'a str)> {
    let rest = name.strip_prefix(prefix)?;
    let (digits, tail) = rest.split_once('.').unwrap_or((rest, ""));
    Some((digits.parse().ok()?, tail))
}

/// `name`'s [`BackwardKey`]: see the module docs.
pub fn backward_key(name: &str) -> BackwardKey {
    // larger block or depth indices are final sooner
    let desc = |i: usize| usize::MAX - i;
    let unit = if let Some((k, tail)) = index_after(name, "mcp_blocks.") {
        (0, desc(k), 0, index_after(tail, "").map_or(0, |(j, _)| desc(j)))
    } else if let Some((k, _)) = index_after(name, "mcp_input_projections.") {
        (0, desc(k), 1, 0)
    } else if let Some((i, _)) = index_after(name, "mcp_hidden_fuser.") {
        (1, desc(i), 0, 0)
    } else if let Some((i, _)) = index_after(name, "blocks.") {
        (3, desc(i), 0, 0)
    } else if name.starts_with("condition_embedder.text_embedder.") {
        (4, 0, 0, 0)
    } else if name.starts_with("condition_embedder_action.") {
        (5, 0, 0, 0)
    } else if name.starts_with("condition_embedder.") {
        (5, 1, 0, 0)
    } else if name.starts_with("action_embedder.") {
        (6, 0, 0, 0)
    } else if name.starts_with("patch_embedding_mlp.") {
        (6, 1, 0, 0)
    } else {
        (2, 0, 0, 0) // the head, and any other parameter at the root
    };
    BackwardKey { unit, name: name.to_string() }
}

/// `names` sorted as `order` lays them out.
pub fn sort_names(names: &mut [String], order: FlatOrder) {
    match order {
        FlatOrder::SortedName => names.sort(),
        FlatOrder::Backward => names.sort_by_cached_key(|n| backward_key(n)),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};
    use nf_model::{ModelConfig, Objective, ObjectiveConfig, Recompute, Rng, WanModel};

    #[test]
    fn keys_follow_the_table() {
        let mut names: Vec<String> = [
            "patch_embedding_mlp.weight",
            "blocks.10.ffn.net.2.bias",
            "blocks.2.attn1.to_q.weight",
            "condition_embedder.time_proj.weight",
            "condition_embedder.text_embedder.linear_1.weight",
            "proj_out.weight",
            "mcp_blocks.0.1.norm2.weight",
            "mcp_blocks.1.0.norm2.weight",
            "mcp_blocks.0.0.norm2.weight",
            "mcp_input_projections.0.weight",
            "mcp_hidden_fuser.2.bias",
            "scale_shift_table",
            "action_embedder.bias",
            "condition_embedder_action.time_proj.bias",
        ]
        .map(String::from)
        .to_vec();
        sort_names(&mut names, FlatOrder::Backward);
        assert_eq!(
            names,
            [
                "mcp_blocks.1.0.norm2.weight",
                "mcp_blocks.0.1.norm2.weight",
                "mcp_blocks.0.0.norm2.weight",
                "mcp_input_projections.0.weight",
                "mcp_hidden_fuser.2.bias",
                "proj_out.weight",
                "scale_shift_table",
                "blocks.10.ffn.net.2.bias",
                "blocks.2.attn1.to_q.weight",
                "condition_embedder.text_embedder.linear_1.weight",
                "condition_embedder_action.time_proj.bias",
                "condition_embedder.time_proj.weight",
                "action_embedder.bias",
                "patch_embedding_mlp.weight",
            ]
        );
        assert_eq!(FlatOrder::from_meta(None), Ok(FlatOrder::SortedName));
        assert_eq!(FlatOrder::from_meta(Some(FlatOrder::Backward.name())), Ok(FlatOrder::Backward));
        assert!(FlatOrder::from_meta(Some("zigzag")).unwrap_err().contains("zigzag"));
    }

    /// The tiny preset at `layers` main layers and `per_depth` blocks per
    /// MCP depth, one forward of 2 samples × 5 frames with chunk size 1 (so
    /// every depth has valid frames and every parameter a gradient), and
    /// the parameter names in the order `backward_with` reports them.
    pub(crate) fn reported_order(layers: usize, per_depth: usize, recompute: (Recompute, usize)) -> Vec<String> {
        let (model, losses) = tiny_losses(layers, per_depth, recompute);
        let names: std::collections::HashMap<_, _> =
            model.params.vars().into_iter().map(|(n, v)| (v.as_tensor().id(), n)).collect();
        let mut order = vec![];
        losses
            .backward_with(&mut |id, _| {
                order.push(names[&id].clone());
                Ok(())
            })
            .unwrap();
        order
    }

    /// See [`reported_order`]: the model and its losses, before the backward
    /// (`recompute`: `objective.recompute` and `recompute_every`).
    pub(crate) fn tiny_losses(
        layers: usize,
        per_depth: usize,
        recompute: (Recompute, usize),
    ) -> (WanModel, nf_model::Losses) {
        let mut cfg = ModelConfig::tiny();
        cfg.layers = layers;
        cfg.mcp.blocks_per_depth = per_depth;
        cfg.mcp.fusion_layers = vec![0, layers / 2, layers - 1];
        let dev = Device::Cpu;
        let model = WanModel::init(&cfg, 5, DType::F32, &dev).unwrap();
        let (b, f, h, w) = (2, 5, 4, 4);
        let mut rng = Rng::new(11);
        let mut t = |shape: &[usize]| Tensor::from_vec(rng.normals_f32(shape.iter().product()), shape, &dev).unwrap();
        let batch = nf_model::Batch {
            latents: t(&[b, cfg.latent_channels, f, h, w]),
            text: Some(t(&[b, cfg.text_len, cfg.text_dim])),
            actions: Some(t(&[b, f, cfg.actions_per_frame, cfg.action_dim])),
        };
        let mut oc = ObjectiveConfig::default();
        oc.mcp_loss_weights.truncate(cfg.mcp.depths);
        (oc.recompute, oc.recompute_every) = recompute;
        let obj = Objective::new(&oc);
        let dims = batch.dims(&cfg).unwrap();
        let mut draws = obj.sample_draws(&model, &dims, 7, 0, 0).unwrap();
        draws.chunk_size = 1;
        let losses = obj.forward_train(&model, &batch, &draws).unwrap();
        (model, losses)
    }

    /// The units (equal keys but for the name) in the order the backward
    /// first reports one of their parameters are the units in the order of
    /// their keys: the static order is the backward's, unit by unit. (With
    /// stored activations the text projection's gradient is final within
    /// `blocks.0`'s backward, between its parameters; it still starts after
    /// `blocks.0` does.) The same with every block recomputed and with
    /// every second one (`objective.recompute_every = 2`).
    #[test]
    fn the_static_order_is_the_order_the_backward_reports() {
        for recompute in [(Recompute::None, 1), (Recompute::Blocks, 1), (Recompute::Blocks, 2)] {
            let reported = reported_order(12, 2, recompute);
            let mut units = vec![];
            for n in &reported {
                let u = backward_key(n).unit;
                if !units.contains(&u) {
                    units.push(u);
                }
            }
            let mut sorted = units.clone();
            sorted.sort();
            assert_eq!(units, sorted, "{recompute:?}: units in reported order vs key order");
            // 3 depths × (2 blocks + W_k), fuser ×2, head, 12 blocks, text, 2 time embedders, 2 input embeddings
            assert_eq!(units.len(), 3 * 3 + 2 + 1 + 12 + 1 + 2 + 2, "{recompute:?}");
        }
    }
}
