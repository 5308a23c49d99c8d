//! The study end to end at tiny sizes on the CPU, and its configs.

use super::*;
use candle_core::{DType, Device, Tensor};

/// The tiny two-stage study of these tests, writing under `dir`: 2 frame
/// rates, baseline and Next Forcing, one seed, 2 steps of each stage.
fn tiny_study(dir: &Path) -> StudyConfig {
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny-cpu.toml");
    let method =
        |name: &str, set: &[&str]| Method { name: name.into(), set: set.iter().map(|s| s.to_string()).collect() };
    StudyConfig {
        base,
        set: [
            "job.log_every=1000",
            "parallel.batch_size=2",
            "data.frames=8",
            "data.streams=1",
            "data.shuffle_buffer=8",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        fps: vec![50.0, 100.0],
        seeds: vec![0],
        steps: 2,
        eval_every: 2,
        world: 1,
        out_dir: dir.join("study"),
        synth: SynthConfig {
            clips: 8,
            duration_s: 1.6,
            channels: 4,
            height: 8,
            width: 8,
            objects: 2,
            seed: 5,
            ..SynthConfig::default()
        },
        heldout_seed: 6,
        rollout: RolloutSettings { clips: 2, context_chunks: 1, chunks: 2, chunk_size: 2, steps: 2, batch: 2 },
        method: vec![
            method("baseline", &["model.mcp.depths=0", "objective.mcp_loss_weights=[]"]),
            method("next-forcing", &[]),
        ],
        pretrain: Some(Pretrain { steps: 2, set: vec![], seed: 7 }),
        temporal_compression: 4,
    }
}

/// A pretraining cut between checkpoints (here: killed after step 3 of 4,
/// its last checkpoint at step 2, no backbone written yet) resumes at that
/// checkpoint and ends with the same backbone, bit for bit, as one
/// straight run.
#[test]
fn a_cut_pretraining_resumes_from_its_last_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let with = |dir: &str, steps: u64, set: &[&str]| {
        let mut c = tiny_study(&tmp.path().join(dir));
        c.pretrain = Some(Pretrain { steps, set: set.iter().map(|s| s.to_string()).collect(), seed: 7 });
        c
    };
    let go = |c: &StudyConfig| {
        pretrain(c, c.pretrain.as_ref().unwrap(), std::sync::Arc::new(nf_worker::StopFlag::default())).unwrap()
    };
    let want = std::fs::read(go(&with("straight", 4, &[]))).unwrap();
    // the cut: 3 steps, no final checkpoint (a killed run writes none)
    let first = go(&with("cut", 3, &["checkpoint.save_final=false"]));
    std::fs::remove_file(&first).unwrap();
    let resumed = with("cut", 4, &[]);
    let got = std::fs::read(go(&resumed)).unwrap();
    assert!(got == want, "the resumed pretraining's backbone differs from the straight run's");
    let metrics = std::fs::read_to_string(resumed.pretrain_dir().join("run").join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> =
        metrics.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?["step"].as_u64()).collect();
    assert_eq!(steps, [1, 2, 3, 3, 4], "resumed from step 2 (eval_every): only the step after it trained again");
}

/// The whole protocol at tiny sizes: a backbone pretrained on both frame
/// rates, both arms post-trained from it, evaluated, summarised.
#[test]
fn the_two_stage_protocol_runs_end_to_end_on_the_cpu() {
    let tmp = tempfile::tempdir().unwrap();
    let c = tiny_study(tmp.path());
    assert_eq!(c.latent_fps(50.0), 12.5);
    let results = c.out_dir.join("results.jsonl");
    // --prepare: the sets and the backbone, no run
    run(&c, &Selection { prepare: true, ..Selection::default() }).unwrap();
    assert!(c.pretrain_dir().join("backbone.safetensors").is_file());
    assert!(c.data_dir(100.0, "heldout").join("done").is_file());
    assert!(read_records(&results).recs.is_empty());
    // then disjoint selections at once, sharing the results file
    let parts = [
        Selection { fps: vec![50.0], ..Selection::default() },
        Selection { fps: vec![100.0], methods: vec!["next-forcing".into()], seeds: vec![0], ..Selection::default() },
    ];
    std::thread::scope(|s| {
        for p in &parts {
            let c = &c;
            s.spawn(move || run(c, p).unwrap());
        }
    });
    assert_eq!(read_records(&results).recs.len(), 3, "fps 50 × 2 arms, fps 100 × next-forcing");
    // the rest: only fps 100's baseline runs
    run(&c, &Selection::default()).unwrap();
    let recs = read_records(&results).recs;
    assert_eq!(recs.len(), 4, "2 frame rates × 2 arms × 1 evaluation: {recs:?}");
    assert!(recs.iter().all(|r| r.val_loss.is_finite() && r.rollout_mse.is_finite()), "{recs:?}");
    // each evaluation carries its segment's training losses: the MCP arm's per depth
    assert!(recs.iter().all(|r| r.train_video.is_some_and(f64::is_finite)), "{recs:?}");
    for r in &recs {
        let active = r.train_mcp.iter().filter(|d| d.is_some()).count();
        match r.method.as_str() {
            "baseline" => assert_eq!(active, 0, "{r:?}"),
            _ => assert!(r.train_mcp.len() == 3 && r.train_mcp[0].is_some(), "{r:?}"),
        }
    }
    // the latents are sampled at fps / 4: 1.6 s at 12.5 latent fps = 20 frames
    let clips = nf_dataset::read_clips(&[c.data_dir(50.0, "train").display().to_string()], Some(1)).unwrap();
    assert_eq!(clips[0].latents.dim(1).unwrap(), 20);
    // stage 2 starts from the backbone: after 2 AdamW steps at lr 1e-3 (or less during
    // warm-up) a post-trained parameter is within a few 1e-3 of the backbone's, and far from
    // the seeded init of its own seed (the backbone was pretrained from seed 7)
    let (backbone, _) = nf_worker::checkpoint::read_tensors(&c.pretrain_dir().join("backbone.safetensors")).unwrap();
    let dir = c.run_dir(50.0, "baseline", 0).join("checkpoints");
    let ckpt = nf_worker::checkpoint::latest(&dir).unwrap();
    let (post, _) = nf_worker::checkpoint::read_tensors(&ckpt.join("model.safetensors")).unwrap();
    let name = "blocks.0.attn1.to_q.weight";
    let diff = |a: &Tensor, b: &Tensor| {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    };
    let from_backbone = diff(&post[name], &backbone[name]);
    assert!(from_backbone < 5e-3, "{name} moved {from_backbone} from the backbone in 2 steps");
    let run0 = RunConfig::load(Some(&c.base), &[]).unwrap();
    let fresh = WanModel::init(&run0.model, 0, DType::F32, &Device::Cpu).unwrap();
    let init = fresh.params.get(name).unwrap();
    assert!(diff(&post[name], &init) > 10.0 * from_backbone, "{name} did not start from the backbone");
    let md = std::fs::read_to_string(c.out_dir.join("summary.md")).unwrap();
    assert!(md.contains("## Gain against frame rate") && md.contains("| next-forcing |"), "{md}");
    assert!(c.out_dir.join("train_loss.png").is_file());
    assert!(md.contains("Protocol: a backbone pretrained 2 steps") && md.contains("fps / 4"), "{md}");
    // one seed: no difference is detectable, and the summary says so
    assert!(md.contains("Can this study tell the arms apart?") && md.contains("| inf% | **no** |"), "{md}");
    // every evaluation names the backbone's bytes and its device; the summary lists
    // them, with no warning while every arm started from one backbone
    let hash = file_digest(&c.pretrain_dir().join("backbone.safetensors")).unwrap();
    assert_eq!(hash.len(), 16);
    assert!(recs.iter().all(|r| r.backbone.as_ref() == Some(&hash) && r.device.as_deref() == Some("cpu")), "{recs:?}");
    assert!(md.contains(&format!("| {hash} | cpu | 4 |")) && !md.contains("different backbones"), "{md}");
    // and where its time went: each segment's steps within its wall time, the evaluation timed
    assert!(
        recs.iter().all(|r| r.step_seconds.is_some_and(|s| s > 0.0 && s <= r.train_seconds)
            && r.eval_seconds.is_some_and(|s| s > 0.0)),
        "{recs:?}"
    );
    assert!(md.contains("## Time") && md.contains("| 50 | next-forcing | 1 |"), "{md}");
    // a second run reuses the backbone and every evaluation
    run(&c, &Selection::default()).unwrap();
    assert_eq!(read_records(&results).recs.len(), 4);
    // rows from another machine's backbone (a resumed study whose pretraining gave
    // other bits) are flagged
    let mut other = recs[0].clone();
    (other.seed, other.backbone) = (9, Some("0123456789abcdef".into()));
    // and an evaluation recorded twice (the first is used) and a line cut off are reported
    let mut again = recs[0].clone();
    again.rollout_mse = 1e6;
    let lines = format!(
        "{}\n{}\n{{\"fps\": 50.0, \"meth\n",
        serde_json::to_string(&other).unwrap(),
        serde_json::to_string(&again).unwrap()
    );
    std::fs::OpenOptions::new().append(true).open(&results).unwrap().write_all(lines.as_bytes()).unwrap();
    summarize(&c).unwrap();
    let md = std::fs::read_to_string(c.out_dir.join("summary.md")).unwrap();
    assert!(md.contains("come from 2 different backbones"), "{md}");
    assert!(md.contains("1 evaluations were recorded more than once"), "{md}");
    assert!(md.contains("**1 lines of results.jsonl are not evaluation records** (lines [7])"), "{md}");
    assert!(!md.contains("1000000"), "the duplicate's value is not used: {md}");
    // a selection the study does not have is refused, naming what it has
    for (bad, want) in [
        (
            Selection { fps: vec![25.0], ..Selection::default() },
            "--fps 25 is not one of the study's frame rates [50.0, 100.0]",
        ),
        (
            Selection { methods: vec!["nf".into()], ..Selection::default() },
            "--method nf is not one of the study's methods [\"baseline\", \"next-forcing\"]",
        ),
        (Selection { seeds: vec![3], ..Selection::default() }, "--seed 3 is not one of the study's seeds [0]"),
    ] {
        let e = run(&c, &bad).unwrap_err().to_string();
        assert!(e.contains(want), "{e}");
    }
}

/// A study run trains on the device its config names: a GPU study's
/// pretraining once ran on the CPU for a whole device call (rank threads
/// compute on the CPU). On a build without CUDA, naming it is an error
/// naming the device, never a silent CPU run; several thread ranks on
/// CUDA are refused with the rule.
#[test]
fn study_runs_train_on_the_device_they_name() {
    let tmp = tempfile::tempdir().unwrap();
    let base = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/tiny-cpu.toml");
    let set = [
        "job.device=\"cuda\"".to_string(),
        format!("job.out_dir=\"{}\"", tmp.path().join("run").display()),
        format!("data.urls=[\"{}\"]", tmp.path().join("data").display()),
    ];
    let mut run = RunConfig::load(Some(&base), &set).unwrap();
    run.synth = None;
    let stop = || std::sync::Arc::new(nf_worker::StopFlag::default());
    let e = train_run(&run, 2, stop()).unwrap_err().to_string();
    assert!(e.contains("world = 2") && e.contains("world = 1"), "{e}");
    if !candle_core::utils::cuda_is_available() {
        let e = train_run(&run, 1, stop()).unwrap_err().to_string();
        assert!(e.contains("CUDA device 0"), "{e}");
    }
}

/// A 50 fps evaluation of `method`, `seed` at `step` with rollout MSE `mse`
/// on `backbone` (the other fields fixed).
fn eval_record(method: &str, seed: u64, step: u64, mse: f64, backbone: &str) -> EvalRecord {
    EvalRecord {
        fps: 50.0,
        method: method.into(),
        seed,
        step,
        val_loss: 0.1,
        rollout_mse: mse,
        mse_per_chunk: vec![],
        abnormal_ratio: None,
        gt_abnormal_ratio: None,
        train_seconds: 1.0,
        step_seconds: None,
        trained_steps: None,
        eval_seconds: None,
        train_video: None,
        train_mcp: vec![],
        backbone: Some(backbone.into()),
        device: None,
    }
}

/// A study resumed on a machine whose pretraining gave other bits (issue
/// 34: GPU pretraining with atomic dQ differs run to run): an arm left
/// unfinished under the old backbone is trained again from the new one,
/// step 500 on, never resumed at the old arm's last step, and the summary's
/// curve of each arm comes from one backbone, never a splice of two. A
/// finished arm is kept whatever its backbone.
#[test]
fn an_arm_is_never_spliced_from_two_backbones() {
    let tmp = tempfile::tempdir().unwrap();
    let mut c = tiny_study(tmp.path());
    (c.steps, c.eval_every) = (2000, 500);
    std::fs::create_dir_all(&c.out_dir).unwrap();
    let rec =
        |method: &str, seed: u64, step: u64, backbone: &str| eval_record(method, seed, step, step as f64, backbone);
    let lines: Vec<EvalRecord> = vec![
        // baseline seed 0: finished under "old"
        rec("baseline", 0, 500, "old"),
        rec("baseline", 0, 1000, "old"),
        rec("baseline", 0, 1500, "old"),
        rec("baseline", 0, 2000, "old"),
        // next-forcing seed 0: 3 evaluations under "old", then 2 under "new"
        rec("next-forcing", 0, 500, "old"),
        rec("next-forcing", 0, 1000, "old"),
        rec("next-forcing", 0, 1500, "old"),
        rec("next-forcing", 0, 1500, "new"),
        rec("next-forcing", 0, 2000, "new"),
        // baseline seed 1: 1 and 1 (the tie goes to the one recorded last)
        rec("baseline", 1, 500, "old"),
        rec("baseline", 1, 500, "new"),
    ];
    let text: String = lines.iter().map(|r| serde_json::to_string(r).unwrap() + "\n").collect();
    std::fs::write(c.out_dir.join("results.jsonl"), text).unwrap();
    let read = read_records(&c.out_dir.join("results.jsonl"));
    assert_eq!((read.all.len(), read.duplicates, read.superseded), (11, 0, 3));
    let of = |m: &str, s: u64| -> Vec<(u64, String)> {
        read.recs
            .iter()
            .filter(|r| r.method == m && r.seed == s)
            .map(|r| (r.step, r.backbone.clone().unwrap()))
            .collect()
    };
    let old = |steps: &[u64]| steps.iter().map(|&s| (s, "old".to_string())).collect::<Vec<_>>();
    assert_eq!(of("baseline", 0), old(&[500, 1000, 1500, 2000]));
    assert_eq!(of("next-forcing", 0), old(&[500, 1000, 1500]), "no step 2000 of the other backbone spliced on");
    assert_eq!(of("baseline", 1), vec![(500, "new".to_string())]);
    let arm = |m: &str, s: u64| (50f32.to_bits(), m.to_string(), s);
    let new = Some("new".to_string());
    // under "new": the finished arm is skipped whole; the unfinished one resumes
    // from its own evaluations under "new" only (it trains 500 and 1000 again)
    assert_eq!(done_steps(&read, &c, &arm("baseline", 0), &new), vec![500, 1000, 1500, 2000]);
    assert_eq!(done_steps(&read, &c, &arm("next-forcing", 0), &new), vec![1500, 2000]);
    // under a third backbone only the finished arm is skipped
    let third = Some("third".to_string());
    assert_eq!(done_steps(&read, &c, &arm("next-forcing", 0), &third), Vec::<u64>::new());
    assert_eq!(done_steps(&read, &c, &arm("baseline", 1), &third), Vec::<u64>::new());
    // the summary says what it left out
    summarize(&c).unwrap();
    let md = std::fs::read_to_string(c.out_dir.join("summary.md")).unwrap();
    assert!(md.contains("3 evaluations of arms trained again from another backbone are left out"), "{md}");
    // the curve means count finished arms only: baseline seed 0's (500 + 1000 + 1500 + 2000) / 4
    assert!(md.contains("| 50 | baseline | 1 | 1250.0000 ± 0.0000 | – |"), "{md}");
    assert!(md.contains("| 50 | old | 1250.0000 (n=1) | – |"), "{md}");
    assert!(!md.contains("| 50 | next-forcing | 1 |"), "an unfinished arm has no curve mean: {md}");
}

#[test]
fn detectable_difference_follows_the_normal_approximation() {
    // 3 seeds of spread 0.01: 2.8 · √(2/3) · 0.01 = 0.022862
    assert!((min_detectable_difference(0.01, 3) - 0.022_862).abs() < 1e-6);
    assert!((min_detectable_difference(0.02, 8) - 0.028).abs() < 1e-12);
    assert!(min_detectable_difference(0.01, 1).is_infinite());
}

/// A study config of the repository and each arm's run config; every
/// clip covers a training window at every frame rate.
fn arms_of(file: &str) -> (StudyConfig, Vec<RunConfig>) {
    let c = StudyConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs").join(file)).unwrap();
    let runs: Vec<RunConfig> = c
        .method
        .iter()
        .map(|m| {
            let (fps, seed) = (c.fps[0], c.seeds[0]);
            let (dir, train) = (c.run_dir(fps, &m.name, seed), c.data_dir(fps, "train"));
            c.arm_run(m, seed, c.steps, &dir, &train, None).unwrap()
        })
        .collect();
    for (m, run) in c.method.iter().zip(&runs) {
        for &fps in &c.fps {
            let frames = (c.synth.duration_s * c.latent_fps(fps)).floor() as usize;
            assert!(frames >= run.data.frames, "{file} {}, {fps} fps: clips of {frames} latent frames", m.name);
        }
    }
    (c, runs)
}

/// configs/study-gpu.toml is the protocol issue 34 asks for: two stages,
/// video frame rates, a main model of at least 20 M parameters, windows of
/// 16 latent frames that every clip covers, MCP at 1 and 3 blocks.
#[test]
fn the_gpu_study_config_follows_the_protocol() {
    let (c, runs) = arms_of("study-gpu.toml");
    assert!(c.pretrain.as_ref().is_some_and(|p| p.steps >= 1000) && c.temporal_compression == 4);
    assert!(c.steps >= 5000 && c.seeds.len() >= 3, "{} steps, {} seeds", c.steps, c.seeds.len());
    let mut blocks = vec![];
    for (m, run) in c.method.iter().zip(&runs) {
        assert!(run.data.frames >= 16, "{}: {} frames", m.name, run.data.frames);
        if run.model.mcp_enabled() {
            blocks.push(run.model.mcp.blocks_per_depth);
        } else {
            let model = WanModel::init(&run.model, 0, DType::F32, &Device::Cpu).unwrap();
            assert!(model.main_param_count() >= 20_000_000, "{} parameters", model.main_param_count());
        }
    }
    blocks.sort();
    assert_eq!(blocks, vec![1, 3]);
    // rollouts of at least a second of motion at every frame rate, inside the window
    let r = &c.rollout;
    let frames = (r.context_chunks + r.chunks) * r.chunk_size;
    assert!(runs.iter().all(|run| frames <= run.data.frames), "{frames} rollout frames");
    for &fps in &c.fps {
        let seconds = (r.chunks * r.chunk_size) as f32 / c.latent_fps(fps);
        assert!(seconds >= 1.0, "{fps} fps: {seconds} s of motion rolled out");
    }
}

/// configs/study-pilot.toml is that protocol at CPU size: two stages,
/// video frame rates, 16-frame windows every clip covers, a baseline.
#[test]
fn the_pilot_config_follows_the_gpu_protocol() {
    let (c, runs) = arms_of("study-pilot.toml");
    assert!(c.pretrain.is_some() && c.temporal_compression == 4);
    assert!(runs.iter().all(|r| r.data.frames >= 16));
    assert!(runs.iter().any(|r| !r.model.mcp_enabled()) && runs.iter().any(|r| r.model.mcp_enabled()));
}

/// The summary of a study whose results came from another machine (the
/// GPU's `results.jsonl`, summarised on a CPU without its data sets): the
/// held-out clips are generated again for the trivial references, and the
/// curve mean's power is stated beside the last step's.
#[test]
fn a_summary_from_results_alone_has_its_references_and_the_curve_means_power() {
    let tmp = tempfile::tempdir().unwrap();
    let mut c = tiny_study(tmp.path());
    (c.steps, c.eval_every, c.seeds) = (2000, 1000, vec![0, 1]);
    std::fs::create_dir_all(&c.out_dir).unwrap();
    let rec = |method: &str, seed: u64, step: u64, mse: f64| eval_record(method, seed, step, mse, "b");
    // curve means: baseline 1.0 and 1.2 (mean 1.1, std 0.1414), next-forcing 0.9 and 0.9
    let lines = [
        rec("baseline", 0, 1000, 1.0),
        rec("baseline", 0, 2000, 1.0),
        rec("baseline", 1, 1000, 1.1),
        rec("baseline", 1, 2000, 1.3),
        rec("next-forcing", 0, 1000, 0.9),
        rec("next-forcing", 0, 2000, 0.9),
        rec("next-forcing", 1, 1000, 1.0),
        rec("next-forcing", 1, 2000, 0.8),
    ];
    let text: String = lines.iter().map(|r| serde_json::to_string(r).unwrap() + "\n").collect();
    std::fs::write(c.out_dir.join("results.jsonl"), text).unwrap();
    assert!(!c.data_dir(50.0, "heldout").exists());
    summarize(&c).unwrap();
    let md = std::fs::read_to_string(c.out_dir.join("summary.md")).unwrap();
    // the references, from held-out clips generated by the summary, equal a second generation's
    let refs = md.lines().find(|l| l.starts_with("| 50 | ") && l.matches('|').count() == 4).expect(&md).to_string();
    std::fs::remove_dir_all(c.out_dir.join("data")).unwrap();
    summarize(&c).unwrap();
    let again = std::fs::read_to_string(c.out_dir.join("summary.md")).unwrap();
    assert!(again.contains(&refs), "{refs} then {again}");
    assert!(md.contains("| 50 | 1.15000 |"), "the last step's power row, with the baseline's mean: {md}");
    // 2.8 · √(2/2) · 0.1414 / 1.1 = 36.0%
    assert!(md.contains("The power of the curve mean") && md.contains("| 50 | 2 | 0.1414 | 36.0% | **no** |"), "{md}");
}

/// A curve's legend names how many seeds its points average, which the
/// config's seed list does not say while arms are unfinished.
#[test]
fn a_curve_legend_counts_the_seeds_it_averages() {
    use super::summary::seeds_label;
    assert_eq!(seeds_label([3, 3, 3].into_iter()), "mean of 3 seeds");
    assert_eq!(seeds_label([3, 2, 1].into_iter()), "mean of 1–3 seeds");
    assert_eq!(seeds_label([1, 1].into_iter()), "1 seed");
    assert_eq!(seeds_label(std::iter::empty()), "no runs");
}

/// The segments of an arm: a fresh arm's, one whose first evaluations were
/// recorded elsewhere (trained through, not evaluated again), one cut after
/// a checkpoint, one killed during an evaluation, and a checkpoint past a
/// step that has no evaluation (an error that says what to remove).
#[test]
fn an_arm_trains_in_the_same_segments_whatever_was_recorded() {
    let steps = [500, 1000, 1500, 2000];
    let plan = |done: &[u64], at: Option<u64>| arm_plan(&steps, done, at).unwrap();
    let fresh = vec![(500, true), (1000, true), (1500, true), (2000, true)];
    assert_eq!(plan(&[], None), fresh);
    assert_eq!(plan(&[500, 1000, 1500], None), [(500, false), (1000, false), (1500, false), (2000, true)]);
    assert_eq!(plan(&[500, 1000, 1500], Some(1000)), [(1500, false), (2000, true)]);
    assert_eq!(plan(&[500], Some(1000)), [(1000, true), (1500, true), (2000, true)]);
    assert_eq!(plan(&[500, 1000, 1500, 2000], None), []);
    assert_eq!(plan(&[500, 1000, 1500, 2000], Some(1000)), []);
    assert_eq!(plan(&[2000], None), [(500, true), (1000, true), (1500, true)], "up to the last missing step only");
    let e = arm_plan(&steps, &[500], Some(1500)).unwrap_err().to_string();
    assert!(e.contains("step 1500, is past step 1000, which has no evaluation"), "{e}");
}
