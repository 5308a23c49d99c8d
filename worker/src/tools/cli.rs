//! The tools' command line: `worker generate`, `rollout-eval`, `plot`,
//! `bench`, `bench-generate`, `check-kernels` and `check-device` as one
//! subcommand enum ([`ToolCmd`], flattened into `worker`'s own by `main.rs`)
//! and one [`run`] that gives each its outcome ([`Done`] / [`Failed`]: `main`
//! prints it and maps it to the exit code). The benches' and checks'
//! tables are printed here; what they measure is [`super::bench`],
//! [`super::gen_bench`] and (feature `cuda`) `super::kernels_check`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Subcommand;

use crate::command::{ConfigArgs, Done, Failed};
use crate::exit::Exit;

/// The tool subcommands of `worker` (beside `train` and `eval-loss`).
#[derive(Subcommand)]
pub enum ToolCmd {
    /// Generate K chunks after the first chunks of clips (KV-cached
    /// autoregressive rollout, `nf_worker::tools::generate`), written as Parquet or safetensors.
    Generate {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[command(flatten)]
        args: super::generate::GenerateArgs,
    },
    /// Roll out held-out clips and report per-chunk MSE and the physics
    /// abnormal ratio as JSON, plus a PNG of one rollout beside its ground truth.
    RolloutEval {
        #[command(flatten)]
        cfg: ConfigArgs,
        #[command(flatten)]
        args: super::eval::RolloutEvalArgs,
    },
    /// Per-depth loss curves of a run (`<run>/metrics.jsonl`) as a PNG, without Grafana.
    Plot {
        /// Run directory (its `job.out_dir`) or a `metrics.jsonl` file.
        #[arg(long)]
        run: PathBuf,
        /// Output PNG (default `<run>/loss.png`).
        #[arg(long)]
        out: Option<PathBuf>,
        /// EMA smoothing factor in [0, 1); 0 draws the raw points.
        #[arg(long, default_value_t = 0.0)]
        smooth: f64,
        /// Picture size, WIDTHxHEIGHT pixels.
        #[arg(long, default_value = "1200x800", value_parser = super::plot::parse_size)]
        size: (u32, u32),
        /// Title (default: the run directory's name and step count).
        #[arg(long)]
        title: Option<String>,
    },
    /// Training-step benchmark of one device (no data loader, no collectives).
    Bench(BenchArgs),
    /// Generation benchmark of one device: the KV-cached rollout of `worker
    /// generate` in standard and parallel mode, CFG off and on (random weights).
    BenchGenerate(GenBenchArgs),
    /// Each fused CUDA kernel vs the composite ops (errors, fwd+bwd times); needs `--features cuda`.
    CheckKernels {
        /// Only the sections whose name contains this (repeatable; for
        /// example `--only k32`): a device call that checks one new
        /// kernel need not pay for every section. Default: all.
        #[arg(long)]
        only: Vec<String>,
    },
    /// Loss terms and gradients on the device vs the CPU f32 path (tiny preset).
    CheckDevice {
        /// f32 or bf16 on the device.
        #[arg(long, default_value = "f32")]
        dtype: String,
        /// Largest relative error accepted (default: 1e-4 for f32, 2e-2 for bf16).
        #[arg(long)]
        tol: Option<f64>,
    },
}

/// What a benchmark runs on: the model preset (optionally fewer layers), the
/// compute dtype and device, the latent geometry, and where its JSON goes.
#[derive(clap::Args)]
pub struct BenchTarget {
    /// Model preset: tiny, small, wan5b.
    #[arg(long, default_value = "small")]
    preset: String,
    /// Override the number of main-model layers (fusion layers are clipped to it).
    #[arg(long)]
    layers: Option<usize>,
    /// bf16 or f32 compute.
    #[arg(long, default_value = "bf16")]
    dtype: String,
    /// cpu or cuda.
    #[arg(long, default_value = "cuda")]
    device: String,
    /// Write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Latent height and width of a frame (the RoboTwin-like 24×20 by default).
    #[arg(long, default_value_t = 24)]
    height: usize,
    #[arg(long, default_value_t = 20)]
    width: usize,
    /// Chunk size M (latent frames per chunk).
    #[arg(long, default_value_t = 2)]
    chunk_size: usize,
}

#[derive(clap::Args)]
pub struct BenchArgs {
    #[command(flatten)]
    target: BenchTarget,
    /// Disable the MCP chain.
    #[arg(long)]
    no_mcp: bool,
    /// Run with and without MCP and report the overhead next to the FLOP share.
    #[arg(long)]
    compare_mcp: bool,
    #[arg(long, default_value_t = 2)]
    batch: usize,
    #[arg(long, default_value_t = 8)]
    frames: usize,
    #[arg(long, default_value_t = 3)]
    warmup: usize,
    #[arg(long, default_value_t = 10)]
    steps: usize,
    /// Recompute each block's activations in backward (objective.recompute = "blocks").
    #[arg(long)]
    recompute: bool,
    /// Recompute only every N-th block of each stack (objective.recompute_every; implies --recompute).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u64).range(1..))]
    recompute_every: Option<u64>,
    /// Also time each primitive of one forward pass (device-synchronised).
    #[arg(long)]
    profile_ops: bool,
}

#[derive(clap::Args)]
pub struct GenBenchArgs {
    #[command(flatten)]
    target: BenchTarget,
    /// Override the MCP blocks per depth (the paper's ablation: 1 or 3).
    #[arg(long)]
    mcp_blocks: Option<usize>,
    #[arg(long, default_value_t = 1)]
    batch: usize,
    #[arg(long, default_value_t = 1)]
    context_chunks: usize,
    #[arg(long, default_value_t = 4)]
    chunks: usize,
    /// Euler steps per trajectory.
    #[arg(long, default_value_t = 25)]
    steps: usize,
    /// Modes to run (comma-separated): standard, parallel.
    #[arg(long, default_value = "standard,parallel", value_delimiter = ',')]
    modes: Vec<nf_model::sample::Mode>,
    /// CFG scales to run (comma-separated; `off` = no CFG).
    #[arg(long, default_value = "off,5", value_delimiter = ',')]
    cfg: Vec<String>,
    /// Actions given for every frame, or generated (world-action mode).
    #[arg(long, value_enum, default_value = "given")]
    actions: super::gen_bench::BenchActions,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// Also time each primitive of one standard rollout (device-synchronised).
    #[arg(long)]
    profile_ops: bool,
    /// CUDA-graph replay of the denoising passes to run (comma-separated:
    /// on, off; both = an A/B of the same rollouts).
    #[arg(long, default_value = "on", value_delimiter = ',')]
    cuda_graphs: Vec<String>,
}

/// Runs one tool command: its output, or the failure `main` reports.
pub fn run(cmd: ToolCmd) -> Result<Done, Failed> {
    let checked =
        |pass: bool| Done::Quiet(if pass { ExitCode::SUCCESS } else { ExitCode::from(Exit::Failure.code() as u8) });
    match cmd {
        ToolCmd::Generate { cfg, args } => super::generate::load_run_config(cfg.config.as_deref(), &cfg.set)
            .and_then(|run| super::generate::run(&run, &args))
            .map(|summary| Done::Print(serde_json::to_string_pretty(&summary).expect("summary serialises")))
            .map_err(|e| Failed::new("worker generate", e.exit())(e.to_string())),
        ToolCmd::RolloutEval { cfg, args } => super::generate::load_run_config(cfg.config.as_deref(), &cfg.set)
            .and_then(|run| super::eval::run(&run, &args))
            .map(Done::Print)
            .map_err(|e| Failed::new("worker rollout-eval", e.exit())(e.to_string())),
        ToolCmd::Plot { run, out, smooth, size, title } => {
            let opts = super::plot::PlotOptions { size, smooth, title };
            super::plot::run(&run, out.as_deref(), &opts)
                .map(|png| Done::Print(png.display().to_string()))
                .map_err(|e| Failed::new("worker plot", e.exit())(e.to_string()))
        }
        ToolCmd::Bench(a) => bench(&a)
            .map(|()| Done::Quiet(ExitCode::SUCCESS))
            .map_err(|e| Failed::new("worker bench", Exit::Failure)(format!("{e:#}"))),
        ToolCmd::BenchGenerate(a) => bench_generate(&a)
            .map(|()| Done::Quiet(ExitCode::SUCCESS))
            .map_err(|e| Failed::new("worker bench-generate", Exit::Failure)(format!("{e:#}"))),
        ToolCmd::CheckKernels { only } => check_kernels(&only)
            .map(checked)
            .map_err(|e| Failed::new("worker check-kernels", Exit::Failure)(format!("{e:#}"))),
        ToolCmd::CheckDevice { dtype, tol } => check_device(&dtype, tol)
            .map(checked)
            .map_err(|e| Failed::new("worker check-device", Exit::Failure)(format!("{e:#}"))),
    }
}

fn parse_dtype(s: &str) -> anyhow::Result<candle_core::DType> {
    match s {
        "f32" => Ok(candle_core::DType::F32),
        "bf16" => Ok(candle_core::DType::BF16),
        other => anyhow::bail!("dtype {other:?}: expected f32 or bf16"),
    }
}

fn bench_device(s: &str) -> anyhow::Result<candle_core::Device> {
    Ok(match s {
        "cpu" => candle_core::Device::Cpu,
        "cuda" => nf_model::cuda_device(0)?,
        other => anyhow::bail!("device {other:?}: expected cpu or cuda"),
    })
}

/// A profile as a markdown table: name, count, ms, share of the total.
fn print_profile(title: &str, head: &str, rows: &[(&str, u64, f64)]) {
    let total: f64 = rows.iter().map(|p| p.2).sum();
    println!("{title}");
    println!("| {head} | ms | share |");
    println!("|---|---|---|---|");
    for (n, c, s) in rows {
        println!("| {n} | {c} | {:.2} | {:.1}% |", s * 1e3, 100.0 * s / total);
    }
}

/// A preset with `layers` main layers (fusion layers clipped to them).
fn bench_model(preset: &str, layers: Option<usize>) -> anyhow::Result<nf_model::ModelConfig> {
    let mut model = nf_model::ModelConfig::preset(preset)?;
    if let Some(l) = layers {
        model.layers = l;
        model.mcp.fusion_layers.retain(|&x| x < l);
        if model.mcp.fusion_layers.is_empty() {
            model.mcp.fusion_layers = vec![l - 1];
        }
        model.mcp.blocks_per_depth = model.mcp.blocks_per_depth.min(l);
    }
    Ok(model)
}

fn bench_generate(a: &GenBenchArgs) -> anyhow::Result<()> {
    use super::gen_bench::{run_gen_bench, GenBenchOptions};
    let mut model = bench_model(&a.target.preset, a.target.layers)?;
    if let Some(n) = a.mcp_blocks {
        model.mcp.blocks_per_depth = n;
    }
    let cfg_scales = a
        .cfg
        .iter()
        .map(|c| match c.as_str() {
            "off" | "none" => Ok(None),
            s => s.parse::<f64>().map(Some).map_err(|_| anyhow::anyhow!("--cfg {s:?}: a number or `off`")),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let graphs = a
        .cuda_graphs
        .iter()
        .map(|g| match g.as_str() {
            "on" => Ok(true),
            "off" => Ok(false),
            s => Err(anyhow::anyhow!("--cuda-graphs {s:?}: on or off")),
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let opts = GenBenchOptions {
        model,
        graphs,
        batch: a.batch,
        chunk_size: a.target.chunk_size,
        height: a.target.height,
        width: a.target.width,
        context_chunks: a.context_chunks,
        chunks: a.chunks,
        steps: a.steps,
        modes: a.modes.clone(),
        cfg_scales,
        actions: a.actions,
        repeats: a.repeats.max(1),
        profile_ops: a.profile_ops,
        dtype: parse_dtype(&a.target.dtype)?,
    };
    let r = run_gen_bench(&opts, &bench_device(&a.target.device)?)?;
    if !r.profile.is_empty() {
        let rows: Vec<(&str, u64, f64)> = r.profile.iter().map(|(n, c, s)| (n.as_str(), *c, *s)).collect();
        print_profile("primitives of one standard rollout (device-synchronised)", "primitive | calls", &rows);
    }
    println!(
        "| preset | layers | MCP blocks | mode | CFG | graphs | chunks/s | per-chunk (ms) | trajectory (ms) | step (ms) | prefill (ms) | KV cache (MiB) |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for x in &r.results {
        println!(
            "| {} | {} | {} | {} | {} | {} | {:.2} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} |",
            a.target.preset,
            opts.model.layers,
            opts.model.mcp.blocks_per_depth,
            x.mode.name(),
            x.cfg_scale.map(|s| s.to_string()).unwrap_or_else(|| "off".into()),
            match (x.cuda_graphs, x.counts.replayed) {
                (false, _) => "off".to_string(),
                (true, n) => format!("{n} of {} passes", x.counts.main_denoise),
            },
            x.chunks_per_s,
            x.per_chunk_s * 1e3,
            x.trajectory_s * 1e3,
            x.pass_s * 1e3,
            x.prefill_s * 1e3,
            x.peak_cache_bytes as f64 / (1u64 << 20) as f64
        );
    }
    for x in r.results.iter().filter(|x| x.graph_error.is_some()) {
        println!("CUDA graph not recorded ({} mode): {}", x.mode.name(), x.graph_error.as_deref().unwrap_or(""));
    }
    for cfg in &opts.cfg_scales {
        if let Some(s) = r.speedup(*cfg) {
            println!(
                "parallel ÷ standard (CFG {}): {s:.2}×; FLOP bound 2/(1 + r) = {:.2}× (r = {:.3}), {:.0}% of it",
                cfg.map(|c| c.to_string()).unwrap_or_else(|| "off".into()),
                r.parallel_flop_bound,
                r.mcp_pass_ratio,
                100.0 * s / r.parallel_flop_bound
            );
        }
    }
    if let Some(p) = &a.target.json {
        std::fs::write(p, serde_json::to_string_pretty(&r)?)?;
    }
    Ok(())
}

fn bench(a: &BenchArgs) -> anyhow::Result<()> {
    use super::bench::{run_bench, BenchOptions};
    let mut model = bench_model(&a.target.preset, a.target.layers)?;
    if a.no_mcp {
        model.mcp.depths = 0;
    }
    let device = bench_device(&a.target.device)?;
    let opts = BenchOptions {
        model,
        batch: a.batch,
        frames: a.frames,
        height: a.target.height,
        width: a.target.width,
        chunk_size: a.target.chunk_size,
        warmup: a.warmup,
        steps: a.steps.max(1),
        dtype: parse_dtype(&a.target.dtype)?,
        profile_ops: a.profile_ops,
        recompute: a.recompute || a.recompute_every.is_some(),
        recompute_every: a.recompute_every.unwrap_or(1) as usize,
    };
    let mut results = vec![run_bench(&opts, &device)?];
    if a.compare_mcp && opts.model.mcp_enabled() {
        let mut base = opts.clone();
        base.model.mcp.depths = 0;
        results.push(run_bench(&base, &device)?);
    }
    println!("| preset | layers | MCP | batch | L | params | step (ms) | fwd | bwd | opt | tokens/s | MFU | peak mem (GiB) |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in &results {
        let recompute = match r.recompute_every {
            0 => String::new(),
            1 => ", recompute".into(),
            n => format!(", recompute every {n}"),
        };
        println!(
            "| {} | {} | {}{recompute} | {} | {} | {:.1}M | {:.1} | {:.1} | {:.1} | {:.1} | {:.0} | {:.1}% | {} |",
            a.target.preset,
            r.preset_layers,
            if r.mcp { "on" } else { "off" },
            r.batch,
            r.seq_len,
            r.params as f64 / 1e6,
            r.median_step_s * 1e3,
            r.median_forward_s * 1e3,
            r.median_backward_s * 1e3,
            r.median_optimizer_s * 1e3,
            r.tokens_per_s,
            r.mfu * 100.0,
            r.peak_memory_gib.map(|g| format!("{g:.1}")).unwrap_or_else(|| "-".into())
        );
    }
    println!(
        "matmul peak measured in this run: {:.1} TFLOP/s ({})",
        results[0].matmul_peak_flops / 1e12,
        a.target.dtype
    );
    for r in &results {
        let ds = match (r.datasheet_peak_flops, r.mfu_datasheet, r.mfu_executed_datasheet) {
            (Some(p), Some(m), Some(x)) => format!(
                "{:.1}% of the datasheet peak {:.1} TFLOP/s (executed FLOPs: {:.1}%)",
                m * 100.0,
                p / 1e12,
                x * 100.0
            ),
            _ => format!("no datasheet peak known for {:?}", r.device_name),
        };
        println!(
            "{} (MCP {}, M = {}): step {:.1} ms, data wait {:.2} ms; MFU {ds}, {:.1}% of the measured matmul rate",
            r.device_name,
            if r.mcp { "on" } else { "off" },
            r.chunk_size,
            r.median_step_s * 1e3,
            r.median_data_wait_s * 1e3,
            r.mfu * 100.0
        );
        println!(
            "host issue: forward {:.1} of {:.1} ms, backward {:.1} of {:.1} ms (near its phase: the host bounds it, or a full launch queue blocked the host)",
            r.median_forward_issue_s * 1e3,
            r.median_forward_s * 1e3,
            r.median_backward_issue_s * 1e3,
            r.median_backward_s * 1e3
        );
    }
    for r in &results {
        if let Some((used, held)) = r.pool_peak_gib {
            let stages: Vec<String> =
                r.pool_stages_gib.iter().map(|(n, u, h)| format!("{n} {u:.1} / {h:.1}")).collect();
            println!("memory pool peaks over the timed steps, GiB (MCP {}): in use {used:.1}, held {held:.1} (before them, in use / held: {})", if r.mcp { "on" } else { "off" }, stages.join(", "));
        }
    }
    for r in &results {
        if !r.forward_profile.is_empty() {
            let mcp = if r.mcp { "on" } else { "off" };
            let fwd: Vec<_> = r.forward_profile.iter().map(|(n, c, s)| (n.as_str(), *c, *s)).collect();
            print_profile(
                &format!("forward by primitive (MCP {mcp}; device-synchronised, so launch gaps are included):"),
                "primitive | calls",
                &fwd,
            );
            let bwd: Vec<_> = r.backward_profile.iter().map(|(n, c, s)| (n.as_str(), *c, *s)).collect();
            print_profile(
                &format!("backward by op (MCP {mcp}; device-synchronised per node), slowest first:"),
                "op | nodes",
                &bwd,
            );
            if let Some(np) = &r.norm_profile {
                let times: Vec<String> = np.times_s.iter().map(|(k, v)| format!("{k} {:.2} ms", v * 1e3)).collect();
                println!(
                    "gradient norm taken apart (MCP {mcp}): {} parts ({} strided, {} values), squared norm {}; {}",
                    np.parts,
                    np.strided_parts,
                    np.strided_values,
                    np.sumsq,
                    times.join(", ")
                );
            }
        }
    }
    if results.len() == 2 {
        let time_ratio = results[0].median_step_s / results[1].median_step_s;
        let flop_ratio = results[0].train_flops_per_step / results[1].train_flops_per_step;
        println!(
            "MCP overhead: step time x{time_ratio:.3} vs FLOPs x{flop_ratio:.3}; overhead / FLOP share = {:.3}",
            (time_ratio - 1.0) / (flop_ratio - 1.0)
        );
    }
    if let Some(p) = &a.target.json {
        std::fs::write(p, serde_json::to_string_pretty(&results)?)?;
    }
    Ok(())
}

fn check_device(dtype: &str, tol: Option<f64>) -> anyhow::Result<bool> {
    let dt = parse_dtype(dtype)?;
    let tol = tol.unwrap_or(if dt == candle_core::DType::F32 { 1e-4 } else { 2e-2 });
    let device =
        if candle_core::utils::cuda_is_available() { nf_model::cuda_device(0)? } else { candle_core::Device::Cpu };
    let rows = super::bench::check_device(&device, dt, tol)?;
    println!("device {device:?}, dtype {dtype}, tolerance {tol:e} (relative)");
    println!("| quantity | relative error | ok |");
    println!("|---|---|---|");
    for r in &rows {
        println!("| {} | {:.3e} | {} |", r.what, r.rel_err, if r.ok { "yes" } else { "NO" });
    }
    Ok(rows.iter().all(|r| r.ok))
}

#[cfg(feature = "cuda")]
fn check_kernels(only: &[String]) -> anyhow::Result<bool> {
    let dev = nf_model::cuda_device(0)?;
    // the rows gathered before an error are printed too: one failing section must not hide the others' results
    let mut rows = vec![];
    let res = super::kernels_check::run(&dev, &mut rows, only).and_then(|()| super::rng_check::run(&dev, &mut rows));
    println!("kernels: {}", nf_model::cuda::KERNELS_DIGEST);
    println!("| kernel check | rel. error | tol | ok | fused ms | composite ms | speed-up |");
    println!("|---|---|---|---|---|---|---|");
    let mut ok = true;
    for r in &rows {
        let pass = r.err <= r.tol && r.err.is_finite();
        ok &= pass;
        let speed = if r.fused_ms > 0.0 && r.composite_ms > 0.0 {
            format!("{:.1}x", r.composite_ms / r.fused_ms)
        } else {
            String::new()
        };
        let t = |v: f64| if v > 0.0 { format!("{v:.3}") } else { String::new() };
        println!(
            "| {} | {:.2e} | {:.0e} | {} | {} | {} | {} |",
            r.what,
            r.err,
            r.tol,
            if pass { "yes" } else { "NO" },
            t(r.fused_ms),
            t(r.composite_ms),
            speed
        );
    }
    res.map_err(|e| anyhow::anyhow!("check-kernels stopped after {} rows: {e}", rows.len()))?;
    // NCCL's communication stream, ordered against candle's (a communicator of one rank)
    println!("| NCCL stream check | ok | detail |");
    println!("|---|---|---|");
    for (what, pass, detail) in crate::collective::nccl::check_stream_ordering(&dev)? {
        ok &= pass;
        println!("| {what} | {} | {detail} |", if pass { "yes" } else { "NO" });
    }
    Ok(ok)
}

#[cfg(not(feature = "cuda"))]
fn check_kernels(_: &[String]) -> anyhow::Result<bool> {
    anyhow::bail!("the fused kernels exist only in a build with --features cuda")
}
