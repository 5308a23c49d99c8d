//! `parallel.reduce_dtype = "bf16"`: gradients cross the wire as bf16 and
//! are summed in f32. The loss curve of a bf16-reduced CPU run beside the
//! f32 one (printed side by side, bounded here, recorded in
//! docs/scaling.md), and the TCP and thread backends agree bit for bit in
//! bf16 as they do in f32. The real binaries, tiny preset, world 2.

mod common;

use common::*;

/// The largest relative loss difference tolerated between the f32- and
/// bf16-reduced runs over 20 steps. bf16 keeps 8 mantissa bits (relative
/// rounding 2^-9 ≈ 2e-3 per gradient value), but Adam normalises each step
/// and the rounding errors do not add up in one direction: seen 1.0e-5 on
/// the 2-core machine (docs/scaling.md). 100× that leaves room for other
/// hosts; a reduction that lost the averaging or a sign is off by 1e-1 or more.
const LOSS_RTOL: f64 = 1e-3;

#[test]
fn bf16_reduction_tracks_the_f32_loss_curve_and_tcp_equals_threads() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let job = |name: &str, ranks: Ranks, dtype: &str| {
        TinyJob::new(&data, &tmp.path().join(name), ranks)
            .batch(1)
            .steps(20)
            .set(&["optimizer.lr=1e-3", &format!("parallel.reduce_dtype=\"{dtype}\"")])
    };
    let f32_run = job("f32", Ranks::Threads(2), "f32").run();
    let bf16_run = job("bf16", Ranks::Threads(2), "bf16").run();
    let (a, b) = (step_log(&f32_run), step_log(&bf16_run));
    assert_eq!((a.len(), b.len()), (20, 20));
    eprintln!("step  loss (f32 reduce)  loss (bf16 reduce)  relative difference");
    let mut worst = 0f64;
    for (x, y) in a.iter().zip(&b) {
        let d = rel(x.total, y.total);
        worst = worst.max(d);
        eprintln!("{:4}  {:17.6}  {:18.6}  {d:.2e}", x.step, x.total, y.total);
    }
    eprintln!("largest relative loss difference over 20 steps: {worst:.2e}");
    assert!(worst <= LOSS_RTOL, "bf16 reduction drifted: relative loss difference {worst:e}");
    let (d, at) = max_abs_diff(&final_weights(&f32_run), &final_weights(&bf16_run));
    assert!(d > 0.0, "bf16 reduction changed nothing: was it applied?");
    eprintln!("max |Δparam| f32 vs bf16 reduction after 20 steps: {d:e} ({at})");

    let tcp = job("tcp-bf16", Ranks::Processes(2), "bf16").steps(5).run();
    let threads = job("threads-bf16-5", Ranks::Threads(2), "bf16").steps(5).run();
    assert_bitwise_equal("bf16 reduction: TCP vs threads", &final_weights(&tcp), &final_weights(&threads));
}
