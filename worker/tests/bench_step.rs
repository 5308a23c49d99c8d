//! `worker bench` drives the trainer's own step: a trainer fed the first
//! batch of a Parquet run as an in-memory batch (what the bench does) takes
//! bit for bit the step the trainer takes on that run.

mod common;

use std::sync::Arc;

use candle_core::Device;
use nf_worker::collective::Solo;
use nf_worker::data::{stream_share, RankData};
use nf_worker::parallel::{Parallelism, ShardMode};
use nf_worker::trainer::StepOutcome;
use nf_worker::{Trainer, WorkerContext};

fn ctx() -> WorkerContext {
    WorkerContext {
        parallel: Parallelism::new(0, 1, 0, ShardMode::None).unwrap(),
        collective: Box::new(Solo),
        device: Device::Cpu,
        step_counter: Arc::default(),
        stop: common::stop(),
        reporter: None,
    }
}

fn report(t: &mut Trainer) -> nf_worker::metrics::StepReport {
    match t.train_step().unwrap().0 {
        StepOutcome::Trained(r) => *r,
        other => panic!("step not trained: {other:?}"),
    }
}

fn bits(t: &Trainer) -> Vec<(String, Vec<u32>)> {
    t.model()
        .params
        .vars()
        .iter()
        .map(|(n, v)| {
            let x = v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            (n.clone(), x.iter().map(|f| f.to_bits()).collect())
        })
        .collect()
}

#[test]
fn a_fixed_batch_takes_the_trainers_step() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    common::write_dataset(&data, 8, 6);
    let cfg = common::config(&data, &dir.path().join("run"), &["job.steps=1", "data.streams=1"]);
    // the batch the run's first step reads
    let share = stream_share(1, 1, 0, cfg.parallel.batch_size, 1).unwrap();
    let mut rd = RankData::open(&cfg.data, &cfg.model, cfg.job.seed, share, None).unwrap();
    let first = rd.fetch().unwrap().batch;

    let mut on_data = Trainer::new(&cfg, ctx()).unwrap();
    let a = report(&mut on_data);
    let mut fixed = Trainer::on_fixed_batch(&cfg, ctx(), first).unwrap();
    let b = report(&mut fixed);
    let (la, lb) = (a.losses.unwrap(), b.losses.unwrap());
    assert_eq!(la.total.to_bits(), lb.total.to_bits(), "{la:?} vs {lb:?}");
    assert_eq!(la.mcp, lb.mcp);
    assert_eq!(a.grad_norm.to_bits(), b.grad_norm.to_bits());
    assert_eq!(a.chunk_size, b.chunk_size);
    assert!(bits(&on_data) == bits(&fixed), "parameters after the step differ");
    // a fixed-batch trainer has no data cursor: saving says so instead of writing a wrong one
    let e = fixed.save_checkpoint().unwrap_err().to_string();
    assert!(e.contains("no data cursor"), "{e}");
}
