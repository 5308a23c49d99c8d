//! Post-training from a pretrained backbone (`[init] from`, issue 29) with
//! the real binaries: a sharded bf16 checkpoint in the diffusers layout,
//! written by Python from a model.safetensors our trainer saved, warm-starts
//! a job of two worker processes (and of two rank threads, identically);
//! strict and non-strict matching; and every kind of bad input, each refused
//! before anything trains with an error naming the file and the tensor.
//!
//! The warm-started runs train one step at `optimizer.lr = 0`, so their
//! final checkpoint holds the weights of step 0 bit for bit (AdamW moves
//! nothing at lr 0), and `metrics.jsonl`'s first line the loss of step 0.
//!
//! Needs `python3` with `safetensors` and `numpy` (scripts/test.sh installs
//! them); the test fails without them. About 30 s on 2 cores.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use candle_core::{DType, Device, Tensor};
use common::*;
use nf_model::{Objective, WanModel};
use nf_worker::RunConfig;

/// The scripts and runs here take no longer than a tiny job.
const T: std::time::Duration = JOB_TIMEOUT;

/// Re-saves a safetensors file (argv[1]) as bf16 (round to nearest even, as
/// torch's `.to(torch.bfloat16)`) in `argv[3]` shards + the diffusers index
/// `diffusion_pytorch_model.safetensors.index.json` under argv[2], and the
/// bf16 values widened back to f32 into argv[4]. numpy has no bfloat16
/// dtype, so the shards' header is written here by the format's spec;
/// safetensors reads the input and writes the widened file.
const PY_SHARD_BF16: &str = r#"
import json, os, sys
import numpy as np
from safetensors.numpy import load_file, save_file
src, out, nshards, widened_path = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4]
tensors = load_file(src)
names = sorted(tensors)
per = -(-len(names) // nshards)
os.makedirs(out, exist_ok=True)
weight_map, widened, total = {}, {}, 0
for s in range(nshards):
    fname = f"diffusion_pytorch_model-{s + 1:05d}-of-{nshards:05d}.safetensors"
    header, blobs, off = {"__metadata__": {"format": "pt"}}, [], 0
    for n in names[s * per:(s + 1) * per]:
        a = tensors[n].astype(np.float32)
        u = a.view(np.uint32).astype(np.uint64)
        b = ((u + 0x7FFF + ((u >> 16) & 1)) >> 16).astype(np.uint16)
        raw = b.astype("<u2").tobytes()
        header[n] = {"dtype": "BF16", "shape": list(a.shape), "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
        total += len(raw)
        weight_map[n] = fname
        widened[n] = (b.astype(np.uint32) << 16).view(np.float32).reshape(a.shape)
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    with open(os.path.join(out, fname), "wb") as f:
        f.write(len(h).to_bytes(8, "little"))
        f.write(h)
        for blob in blobs:
            f.write(blob)
with open(os.path.join(out, "diffusion_pytorch_model.safetensors.index.json"), "w") as f:
    json.dump({"metadata": {"total_size": total}, "weight_map": weight_map}, f, indent=2)
save_file(widened, widened_path)
print(json.dumps({"tensors": len(names), "shards": nshards}))
"#;

fn python() -> PathBuf {
    let python = require_tool("python3", "apt-get install python3; then python3 -m pip install safetensors numpy");
    let probe = Command::new(&python).args(["-c", "import safetensors, numpy"]).output().expect("running python3");
    assert!(
        probe.status.success(),
        "python3 lacks safetensors/numpy (python3 -m pip install safetensors numpy; scripts/test.sh does):\n{}",
        String::from_utf8_lossy(&probe.stderr)
    );
    python
}

/// A safetensors file written by the format's spec: (name, dtype, shape, raw bytes).
fn write_raw(path: &Path, tensors: &[(String, &str, Vec<usize>, Vec<u8>)]) {
    nf_worker::weights::write_raw_safetensors(path, tensors).unwrap();
}

fn f32_bytes(t: &Tensor) -> Vec<u8> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// The tiny model's parameters of init seed `seed`, as (name, F32, shape, bytes), sorted.
fn raw_params(seed: u64) -> Vec<(String, &'static str, Vec<usize>, Vec<u8>)> {
    let m = WanModel::init(&nf_model::ModelConfig::tiny(), seed, DType::F32, &Device::Cpu).unwrap();
    m.params.vars().into_iter().map(|(n, v)| (n, "F32", v.dims().to_vec(), f32_bytes(v.as_tensor()))).collect()
}

/// `worker train` (one rank) on the tiny synthetic set under `tmp`: 1 step
/// at lr 0 with `extra` overrides; (exit code, stdout, stderr).
fn worker_train(tmp: &Path, extra: &[String]) -> (i32, String, String) {
    let job = TinyJob::new(&tmp.join("data"), &tmp.join("out"), Ranks::Threads(1)).steps(1).set(&["optimizer.lr=0.0"]);
    let mut cmd = Command::new(bin("worker"));
    cmd.arg("train").arg("--config").arg(tiny_config());
    for s in job.sets.iter().chain(extra) {
        cmd.args(["--set", s]);
    }
    run(&mut cmd, T)
}

/// Bad `init.from` input: `worker train` exits `code`, its stderr names every
/// one of `names`, and nothing was trained (no metrics line, no checkpoint).
fn assert_refused(tmp: &Path, from: &Path, code: i32, names: &[&str]) {
    let (c, out, err) = worker_train(tmp, &[format!("init.from=\"{}\"", from.display())]);
    let shown = format!("exit {c}\n--- stdout ---\n{out}\n--- stderr ---\n{err}");
    assert_eq!(c, code, "expected exit {code}\n{shown}");
    for n in names {
        assert!(err.contains(n), "stderr does not name `{n}`\n{shown}");
    }
    let out_dir = tmp.join("out");
    assert!(!out_dir.join("metrics.jsonl").exists(), "a step was logged\n{shown}");
    assert!(
        nf_worker::checkpoint::complete(&out_dir.join("checkpoints")).is_empty(),
        "a checkpoint was written\n{shown}"
    );
}

fn losses(v: &serde_json::Value) -> Vec<f64> {
    let mut out = vec![v["video"].as_f64().unwrap(), v["action"].as_f64().unwrap(), v["total"].as_f64().unwrap()];
    out.extend(v["mcp"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()));
    out
}

#[test]
fn a_python_sharded_bf16_checkpoint_warm_starts_worker_processes_and_threads_alike() {
    let tmp = tempfile::tempdir().unwrap();
    let t = tmp.path();
    // 1. a model.safetensors saved by our trainer (2 trained steps: not an init)
    let src = TinyJob::new(&t.join("data"), &t.join("src"), Ranks::Threads(1)).steps(2).run();
    let src_file = latest_checkpoint(&src).join("model.safetensors");
    // 2. Python: bf16, 3 shards + the diffusers index, and the widened f32 values
    let (release, widened) = (t.join("release"), t.join("widened.safetensors"));
    let mut py = Command::new(python());
    py.args(["-c", PY_SHARD_BF16]).arg(&src_file).arg(&release).arg("3").arg(&widened);
    let said = run_ok(&mut py, T);
    assert!(said.contains("\"shards\": 3"), "{said}");
    let index = release.join("diffusion_pytorch_model.safetensors.index.json");
    let widened = tensors(&widened);
    // a null text embedding for text dropout (and CFG), from a file
    let null_file = t.join("null_text.safetensors");
    let null = Tensor::from_vec(nf_model::Rng::new(9).normals_f32(4 * 16), (4, 16), &Device::Cpu).unwrap();
    candle_core::safetensors::save(&HashMap::from([("text_emb".to_string(), null.clone())]), &null_file).unwrap();

    // 3. warm start: two worker processes, shard = optimizer, the index path;
    //    text dropout and an action channel mask on
    let post = [
        format!("init.from=\"{}\"", index.display()),
        "optimizer.lr=0.0".into(),
        "objective.text_dropout=0.5".into(),
        format!("objective.null_text=\"{}\"", null_file.display()),
        "objective.action_channels=[0, 2]".into(),
    ];
    let post: Vec<&str> = post.iter().map(String::as_str).collect();
    let procs =
        TinyJob::new(&t.join("data"), &t.join("procs"), Ranks::Processes(2)).shard("optimizer").steps(1).set(&post);
    let out = procs.run();
    let step0 = final_weights(&out);
    let cfg = RunConfig::load(Some(&tiny_config()), &procs.sets).unwrap();
    let (layers, nb) = (cfg.model.layers, cfg.model.mcp.blocks_per_depth);
    let fresh = WanModel::init(&cfg.model, cfg.job.seed, DType::F32, &Device::Cpu).unwrap().params.tensors();
    let mut expected: HashMap<String, Tensor> = HashMap::new();
    for (name, t0) in &step0 {
        let want = if let Some(rest) = name.strip_prefix("mcp_blocks.") {
            // mcp_blocks.{k}.{j}.x ← blocks.{L−nb+j}.x of the *loaded* weights
            let (_k, rest) = rest.split_once('.').unwrap();
            let (j, x) = rest.split_once('.').unwrap();
            widened[&format!("blocks.{}.{x}", layers - nb + j.parse::<usize>().unwrap())].clone()
        } else if name.starts_with("mcp_") {
            fresh[name].clone() // fusion MLP and W_k: their usual init
        } else {
            widened[name].clone()
        };
        assert_eq!(abs_diff(t0, &want), 0.0, "{name} at step 0 is not the expected value");
        expected.insert(name.clone(), want);
    }
    assert_eq!(step0.len(), fresh.len(), "parameters of the warm-started model");
    // the file's own (trained) MCP tensors were not used
    assert!(abs_diff(&widened["mcp_hidden_fuser.0.weight"], &fresh["mcp_hidden_fuser.0.weight"]) > 0.0);

    // 4. the loss of step 0 = `worker eval-loss` on the expected weights and
    //    the global batch of step 0 with its draws (rebuilt here at world 1)
    let expected_file = t.join("expected.safetensors");
    candle_core::safetensors::save(&expected, &expected_file).unwrap();
    let share = nf_worker::data::stream_share(cfg.data.streams, 1, 0, 2 * cfg.parallel.batch_size, 1).unwrap();
    let mut data = nf_worker::data::RankData::open(&cfg.data, &cfg.model, cfg.job.seed, share, None).unwrap();
    let batch = data.fetch().unwrap().batch;
    let model = WanModel::load(&cfg.model, &expected_file, DType::F32, &Device::Cpu).unwrap();
    let draws = Objective::new(&cfg.objective)
        .sample_draws(&model, &batch.dims(&cfg.model).unwrap(), cfg.job.seed, 0, 0)
        .unwrap();
    assert!(
        draws.text_drop.contains(&true) && draws.text_drop.contains(&false),
        "the test wants dropped and kept texts: {:?}",
        draws.text_drop
    );
    let batch_file = t.join("batch0.safetensors");
    nf_model::explicit::save(&batch_file, &batch, &draws).unwrap();
    let mut eval = Command::new(bin("worker"));
    eval.args(["eval-loss", "--config"])
        .arg(tiny_config())
        .arg("--weights")
        .arg(&expected_file)
        .arg("--batch")
        .arg(&batch_file);
    for s in &procs.sets {
        eval.args(["--set", s]);
    }
    let eval_out = run_ok(&mut eval, T);
    let eval_losses =
        losses(&serde_json::from_str(&eval_out).unwrap_or_else(|e| panic!("eval-loss JSON: {e}\n{eval_out}")));
    let log = step_log(&out);
    let trained = losses(&log[0].json["losses"]);
    assert_eq!(trained.len(), eval_losses.len());
    for (i, (a, b)) in trained.iter().zip(&eval_losses).enumerate() {
        assert!(
            rel(*b, *a) < 1e-5,
            "loss term {i} of step 0: trainer {a} vs eval-loss {b} (all: {trained:?} vs {eval_losses:?})"
        );
    }

    // 5. the same warm start with ranks as threads (shard = none, the
    //    directory instead of the index): the same step-0 weights and losses
    let threads = TinyJob::new(&t.join("data"), &t.join("threads"), Ranks::Threads(2))
        .steps(1)
        .set(&post)
        .set(&[format!("init.from=\"{}\"", release.display()).as_str()]);
    let out_t = threads.run();
    assert_bitwise_equal("threads vs processes at step 0", &final_weights(&out_t), &step0);
    let lt = losses(&step_log(&out_t)[0].json["losses"]);
    for (a, b) in trained.iter().zip(&lt) {
        assert!(rel(*a, *b) < 1e-6, "processes {trained:?} vs threads {lt:?}");
    }

    // 6. the warm-started run resumes its own checkpoint: init.from is ignored, logged
    let again = procs.clone().steps(2);
    let mut cmd = again.command();
    let (code, o, e) = run(&mut cmd, T);
    let all = format!("{o}\n{e}");
    assert_eq!(code, 0, "{all}");
    assert!(
        all.contains("is ignored: a checkpoint exists, resuming from"),
        "no log line about init.from being ignored:\n{all}"
    );
    let state = nf_worker::checkpoint::read_train_state(&latest_checkpoint(&out)).unwrap();
    assert_eq!(state.step, 2, "resumed from step 1 and trained to 2");
    assert_eq!(step_log(&out).iter().map(|l| l.step).collect::<Vec<_>>(), vec![1, 2]);
}

#[test]
fn strict_init_names_every_missing_unexpected_and_misshaped_tensor_and_non_strict_loads_the_rest() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("backbone.safetensors");
    let (missing, misshaped, unexpected) =
        ("blocks.1.attn1.to_k.weight", "blocks.2.ffn.net.0.proj.weight", "blocks.0.attn1.to_q.lora_A.weight");
    let mut params = raw_params(5);
    params.retain(|p| p.0 != missing);
    let mis = params.iter_mut().find(|p| p.0 == misshaped).unwrap();
    assert_eq!(mis.2, vec![128, 64]);
    mis.2 = vec![64, 128]; // transposed: the same bytes, the wrong shape
    params.push((unexpected.into(), "F32", vec![4, 64], vec![0; 4 * 64 * 4]));
    write_raw(&file, &params);

    let strict = tmp.path().join("strict");
    assert_refused(
        &strict,
        &file,
        8,
        &[
            &format!("missing {missing} (expected [64, 64])"),
            &format!("unexpected {unexpected} (found [4, 64])"),
            &format!("wrong shape {misshaped}: expected [128, 64], found [64, 128]"),
            "init.strict = false loads what matches",
        ],
    );

    let lax = tmp.path().join("lax");
    let (c, out, err) = worker_train(&lax, &[format!("init.from=\"{}\"", file.display()), "init.strict=false".into()]);
    assert_eq!(c, 0, "--- stdout ---\n{out}\n--- stderr ---\n{err}");
    assert!(
        err.contains("3 did not match") && err.contains(missing) && err.contains(misshaped) && err.contains(unexpected),
        "{err}"
    );
    let got = final_weights(&lax.join("out"));
    let file_t = tensors(&file);
    let fresh = WanModel::init(&nf_model::ModelConfig::tiny(), 0, DType::F32, &Device::Cpu).unwrap().params.tensors();
    for (name, t0) in &got {
        let want = if name == missing
            || name == misshaped
            || name.starts_with("mcp_hidden_fuser")
            || name.starts_with("mcp_input_projections")
        {
            &fresh[name]
        } else if let Some(x) = name
            .strip_prefix("mcp_blocks.0.0.")
            .or(name.strip_prefix("mcp_blocks.1.0."))
            .or(name.strip_prefix("mcp_blocks.2.0."))
        {
            &file_t[&format!("blocks.3.{x}")]
        } else {
            &file_t[name]
        };
        assert_eq!(abs_diff(t0, want), 0.0, "{name}");
    }
}

#[test]
fn init_from_a_path_that_does_not_exist_is_a_config_error() {
    let tmp = tempfile::tempdir().unwrap();
    let nowhere = tmp.path().join("no-such-release");
    assert_refused(tmp.path(), &nowhere, 2, &["no-such-release", "no such file or directory"]);
}

#[test]
fn an_index_that_names_a_missing_shard_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("release");
    std::fs::create_dir_all(&dir).unwrap();
    let params = raw_params(1);
    let (a, b) = params.split_at(params.len() / 2);
    write_raw(&dir.join("model-00001-of-00002.safetensors"), a);
    let mut map = serde_json::Map::new();
    for (n, ..) in a {
        map.insert(n.clone(), "model-00001-of-00002.safetensors".into());
    }
    for (n, ..) in b {
        map.insert(n.clone(), "model-00002-of-00002.safetensors".into());
    }
    let index = dir.join("model.safetensors.index.json");
    std::fs::write(&index, serde_json::json!({"weight_map": map}).to_string()).unwrap();
    assert_refused(
        tmp.path(),
        &dir,
        8,
        &["model.safetensors.index.json", "model-00002-of-00002.safetensors is missing", &b[0].0],
    );
}

#[test]
fn a_truncated_shard_is_refused_naming_the_tensor_it_cuts() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("cut.safetensors");
    write_raw(&file, &raw_params(1));
    let bytes = std::fs::read(&file).unwrap();
    std::fs::write(&file, &bytes[..bytes.len() - 1000]).unwrap();
    // the first tensor (in file order) whose bytes run past the new end
    let params = raw_params(1);
    let data: usize = params.iter().map(|p| p.3.len()).sum();
    let mut end = 0;
    let cut = params.iter().find(|p| {
        end += p.3.len();
        end > data - 1000
    });
    let cut = format!("tensor `{}`", cut.unwrap().0);
    assert_refused(tmp.path(), &file, 8, &["cut.safetensors", "truncated", &cut]);
}

#[test]
fn a_tensor_with_nan_or_inf_is_refused() {
    for (what, bad) in [("nan", f32::NAN), ("inf", f32::NEG_INFINITY)] {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join(format!("{what}.safetensors"));
        let mut params = raw_params(1);
        let p = params.iter_mut().find(|p| p.0 == "blocks.1.attn1.to_q.weight").unwrap();
        p.3[40..44].copy_from_slice(&bad.to_le_bytes());
        write_raw(&file, &params);
        assert_refused(
            tmp.path(),
            &file,
            8,
            &[&format!("{what}.safetensors"), "`blocks.1.attn1.to_q.weight`", "1 non-finite", "flat index 10"],
        );
    }
}

#[test]
fn a_tensor_of_dtype_int8_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("int8.safetensors");
    let mut params = raw_params(1);
    let p = params.iter_mut().find(|p| p.0 == "proj_out.weight").unwrap();
    let n: usize = p.2.iter().product();
    (p.1, p.3) = ("I8", vec![1u8; n]);
    write_raw(&file, &params);
    assert_refused(tmp.path(), &file, 8, &["int8.safetensors", "`proj_out.weight`", "dtype I8", "BF16, F16 or F32"]);
}

#[test]
fn init_from_a_step_directory_with_mcp_from_file_loads_every_tensor_of_it() {
    let tmp = tempfile::tempdir().unwrap();
    // a Next Forcing run's step-N/ (trained: its MCP tensors are not copies of anything)
    let (c, out, err) = worker_train(&tmp.path().join("nf"), &["optimizer.lr=1e-3".into(), "job.steps=2".into()]);
    assert_eq!(c, 0, "--- stdout ---\n{out}\n--- stderr ---\n{err}");
    let step = latest_checkpoint(&tmp.path().join("nf/out"));
    let from = [format!("init.from=\"{}\"", step.display()), "init.mcp=\"from_file\"".into()];
    let (c, out, err) = worker_train(&tmp.path().join("post"), &from);
    assert_eq!(c, 0, "--- stdout ---\n{out}\n--- stderr ---\n{err}");
    assert!(err.contains("MCP depth blocks read from the file"), "{err}");
    assert_bitwise_equal(
        "step 0 of the post-training run vs the step-N/ it started from",
        &final_weights(&tmp.path().join("post/out")),
        &tensors(&step.join("model.safetensors")),
    );
}
