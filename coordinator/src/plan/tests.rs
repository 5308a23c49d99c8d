use super::*;

/// docs/scaling.md's example: 3 buckets, 2 GPUs of one node at 10 GB/s.
fn example_profile() -> StepProfile {
    StepProfile {
        forward_ms: 10.0,
        backward_ms: 20.0,
        optimizer_ms: 4.0,
        data_ms: 1.0,
        tokens: 1000.0,
        layers: 0,
        buckets: None,
    }
}

fn example_buckets() -> Vec<BucketTiming> {
    vec![
        BucketTiming { values: 12_500_000, ready_ms: 5.0 },
        BucketTiming { values: 25_000_000, ready_ms: 12.0 },
        BucketTiming { values: 12_500_000, ready_ms: 20.0 },
    ]
}

fn example_cluster() -> Cluster {
    Cluster { gpus_per_node: 8, intra_gbps: 10.0, inter_gbps_per_gpu: 1.0, latency_us: 10.0, inter_latency_us: 10.0 }
}

fn scenario(gpus: usize, overlap: bool, reduce: WireDtype) -> Scenario {
    Scenario { gpus, overlap, accumulate: 1, reduce, shard: ShardMode::None, gather: WireDtype::F32 }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9 * b.abs().max(1.0)
}

fn step(s: &Scenario) -> Prediction {
    predict(&example_profile(), &example_buckets(), &example_cluster(), s).unwrap()
}

#[test]
fn the_docs_hand_computed_example() {
    use WireDtype::{Bf16, F32};
    // no overlap, f32: 1 + 10 + 20 compute, 5.01 + 10.01 + 5.01 reduce, 0.01 agreement, 4 optimizer
    let p = step(&scenario(2, false, F32));
    assert!(close(p.reduce_ms, 20.03) && close(p.exposed_comm_ms, 20.04), "{p:?}");
    assert!(close(p.step_ms, 55.04) && close(p.single_gpu_step_ms, 35.0), "{p:?}");
    assert!(close(p.efficiency, 35.0 / 55.04) && close(p.tokens_per_s, 2000.0 / 0.05504), "{p:?}");
    // overlap, f32: backward 11..31; buckets final at 16, 23, 31 finish at 21.01, 33.01, 38.02
    let p = step(&scenario(2, true, F32));
    assert!(close(p.exposed_comm_ms, 7.03) && close(p.step_ms, 42.03), "{p:?}");
    // overlap, bf16: 18.51, 28.01, 33.51
    let p = step(&scenario(2, true, Bf16));
    assert!(close(p.reduce_ms, 10.03) && close(p.exposed_comm_ms, 2.52) && close(p.step_ms, 37.52), "{p:?}");
    // no overlap, bf16
    assert!(close(step(&scenario(2, false, Bf16)).step_ms, 45.04));
    // accumulate 2, overlap, f32: the last backward runs 42..62, finishes 52.01, 64.01, 69.02
    let p = step(&Scenario { accumulate: 2, ..scenario(2, true, F32) });
    assert!(close(p.step_ms, 73.03) && close(p.single_gpu_step_ms, 66.0) && close(p.efficiency, 66.0 / 73.03), "{p:?}");
    // shard = optimizer, overlap, f32: reduce-scatter 2.51, 5.01, 2.51 finishing 18.51, 28.01, 33.51;
    // two agreements, AdamW on half (2 ms), the f32 all-gather 10.03
    let p = step(&Scenario { shard: ShardMode::Optimizer, ..scenario(2, true, F32) });
    assert!(close(p.gather_ms, 10.03) && close(p.optimizer_ms, 2.0), "{p:?}");
    assert!(close(p.exposed_comm_ms, 2.51 + 0.02 + 10.03) && close(p.step_ms, 45.56), "{p:?}");
    // shard = full: the same reduce-scatters, the parameters gathered twice (forward, recomputed backward)
    let f = step(&Scenario { shard: ShardMode::Full, ..scenario(2, true, F32) });
    assert!(close(f.gather_ms, 2.0 * 10.03) && close(f.optimizer_ms, 2.0), "{f:?}");
    assert!(close(f.step_ms, 45.56 + 10.03), "{f:?}");
}

/// Deterministic pseudo-random buckets over a backward of `backward_ms`.
fn scattered_buckets(n: usize, backward_ms: f64, seed: u64) -> Vec<BucketTiming> {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
    let mut next = || {
        x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (x >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut ready: Vec<f64> = (0..n).map(|_| next() * backward_ms).collect();
    ready.sort_by(f64::total_cmp);
    ready.iter().map(|&r| BucketTiming { values: 1 + (next() * 5e7) as u64, ready_ms: r }).collect()
}

#[test]
fn overlap_is_never_slower_than_no_overlap() {
    let profile = example_profile();
    for seed in 0..8 {
        let buckets = scattered_buckets(1 + seed as usize * 5, profile.backward_ms, seed);
        for inter in [0.5, 50.0] {
            let cluster = Cluster { inter_gbps_per_gpu: inter, ..Cluster::default() };
            for gpus in [2, 8, 16, 64] {
                for accumulate in [1, 3] {
                    for reduce in [WireDtype::F32, WireDtype::Bf16] {
                        for shard in [ShardMode::None, ShardMode::Optimizer] {
                            let s =
                                Scenario { gpus, overlap: false, accumulate, reduce, shard, gather: WireDtype::F32 };
                            let off = predict(&profile, &buckets, &cluster, &s).unwrap();
                            let on = predict(&profile, &buckets, &cluster, &Scenario { overlap: true, ..s }).unwrap();
                            assert!(on.step_ms <= off.step_ms + 1e-9, "{s:?}: on {} > off {}", on.step_ms, off.step_ms);
                            assert!(on.exposed_comm_ms >= 0.0 && on.efficiency >= off.efficiency - 1e-12, "{s:?}");
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn one_gpu_has_efficiency_one_and_no_communication() {
    for overlap in [false, true] {
        for reduce in [WireDtype::F32, WireDtype::Bf16] {
            for shard in [ShardMode::None, ShardMode::Optimizer] {
                for accumulate in [1, 4] {
                    let s = Scenario { gpus: 1, overlap, accumulate, reduce, shard, gather: WireDtype::F32 };
                    let p = step(&s);
                    assert_eq!(p.efficiency, 1.0, "{s:?}");
                    assert_eq!(p.exposed_comm_ms, 0.0, "{s:?}");
                    assert_eq!(p.step_ms, p.single_gpu_step_ms, "{s:?}");
                    assert!(close(p.step_ms, accumulate as f64 * 31.0 + 4.0), "{s:?}");
                }
            }
        }
    }
}

#[test]
fn bf16_halves_the_bandwidth_term() {
    let buckets = example_buckets();
    let n = buckets.len() as f64;
    for gpus in [2, 8, 16, 64] {
        let cluster = Cluster::default();
        let link = cluster.link(gpus).unwrap();
        let f32 = predict(&example_profile(), &buckets, &cluster, &scenario(gpus, false, WireDtype::F32)).unwrap();
        let bf16 = predict(&example_profile(), &buckets, &cluster, &scenario(gpus, false, WireDtype::Bf16)).unwrap();
        let lat = n * link.latency_us * 1e-3;
        assert!(
            close(bf16.reduce_ms - lat, (f32.reduce_ms - lat) / 2.0),
            "{gpus}: {} vs {}",
            bf16.reduce_ms,
            f32.reduce_ms
        );
        // and the bandwidth term is the ring's: 2(W−1)/W of 4-byte values over the bus
        let values: u64 = buckets.iter().map(|b| b.values).sum();
        let w = gpus as f64;
        assert!(close(f32.reduce_ms - lat, values as f64 * 4.0 * 2.0 * (w - 1.0) / w / (link.busbw_gbps * 1e6)));
    }
}

#[test]
fn the_network_limits_the_bus_only_past_one_node() {
    let c = Cluster { inter_gbps_per_gpu: 25.0, ..Cluster::default() };
    assert_eq!(c.link(8).unwrap(), Link { gpus: 8, nodes: 1, busbw_gbps: 350.0, latency_us: 15.0 });
    // 8 NICs × 25 GB/s = 200 GB/s, below NVLink's 350
    assert_eq!(c.link(16).unwrap(), Link { gpus: 16, nodes: 2, busbw_gbps: 200.0, latency_us: 40.0 });
    // 8 × 50 = 400 GB/s: NVLink's 350 is the limit again
    assert_eq!(Cluster::default().link(64).unwrap().busbw_gbps, 350.0);
}

#[test]
fn derived_buckets_become_final_in_flat_order_in_proportion_to_their_values() {
    // the trainer's flat space is in reverse execution order: bucket 0 is final first
    let b = buckets_in_flat_order(&[10, 30, 60], 20.0);
    assert_eq!(b.iter().map(|x| x.values).collect::<Vec<_>>(), vec![10, 30, 60]);
    assert!(close(b[0].ready_ms, 2.0) && close(b[1].ready_ms, 8.0) && close(b[2].ready_ms, 20.0), "{b:?}");
}

#[test]
fn accumulation_amortises_the_reduction() {
    let mut last = 0.0;
    for k in [1, 2, 4, 8] {
        let e = step(&Scenario { accumulate: k, ..scenario(2, false, WireDtype::F32) }).efficiency;
        assert!(e > last, "accumulate {k}: {e} after {last}");
        last = e;
    }
}

#[test]
fn bad_input_names_the_value() {
    let err =
        |s: &Scenario, c: &Cluster, p: &StepProfile, b: &[BucketTiming]| predict(p, b, c, s).unwrap_err().to_string();
    let (p, b, c) = (example_profile(), example_buckets(), example_cluster());
    let e = err(&scenario(0, true, WireDtype::F32), &c, &p, &b);
    assert!(e.contains("gpus") && e.contains("got 0"), "{e}");
    let e = err(&Scenario { accumulate: 0, ..scenario(2, true, WireDtype::F32) }, &c, &p, &b);
    assert!(e.contains("accumulate") && e.contains("got 0"), "{e}");
    let e = err(&scenario(2, true, WireDtype::F32), &Cluster { intra_gbps: -350.0, ..c.clone() }, &p, &b);
    assert!(e.contains("intra_gbps") && e.contains("-350"), "{e}");
    let e = err(&scenario(16, true, WireDtype::F32), &Cluster { inter_gbps_per_gpu: 0.0, ..c.clone() }, &p, &b);
    assert!(e.contains("inter_gbps_per_gpu") && e.contains("got 0"), "{e}");
    let e = err(&scenario(2, true, WireDtype::F32), &Cluster { latency_us: f64::NAN, ..c.clone() }, &p, &b);
    assert!(e.contains("latency_us") && e.contains("NaN"), "{e}");
    let e = err(&scenario(12, true, WireDtype::F32), &c, &p, &b);
    assert!(e.contains("12 GPUs") && e.contains("nodes of 8"), "{e}");
    let e = err(&scenario(2, true, WireDtype::F32), &c, &StepProfile { backward_ms: -1.0, ..p.clone() }, &b);
    assert!(e.contains("backward_ms") && e.contains("-1"), "{e}");
    let late = [BucketTiming { values: 5, ready_ms: 25.0 }];
    let e = err(&scenario(2, true, WireDtype::F32), &c, &p, &late);
    assert!(e.contains("bucket 0") && e.contains("25") && e.contains("0..=20"), "{e}");
    let empty = [BucketTiming { values: 0, ready_ms: 1.0 }];
    assert!(err(&scenario(2, true, WireDtype::F32), &c, &p, &empty).contains("values is 0"));
    assert!(err(&scenario(2, true, WireDtype::F32), &c, &p, &[]).contains("empty"));
}

#[test]
fn a_profile_file_rejects_unknown_fields() {
    let ok: StepProfile = serde_json::from_str(r#"{"forward_ms": 1, "backward_ms": 2, "optimizer_ms": 3}"#).unwrap();
    assert_eq!((ok.data_ms, ok.tokens, ok.layers, ok.buckets), (0.0, 0.0, 0, None));
    let e = serde_json::from_str::<StepProfile>(r#"{"forward_ms": 1, "backward_ms": 2, "optimizer_ms": 3, "fwd": 1}"#)
        .unwrap_err();
    assert!(e.to_string().contains("fwd"), "{e}");
}
