//! The rendezvous server of the real `coordinator` binary (in `serve`
//! mode, no workers spawned) against real TCP clients on loopback: bad
//! peers are refused or dropped and logged while good workers are assigned,
//! the job completes, fails, restarts and stops as documented.

mod common;

use std::io::Write;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::*;
use nf_worker::exit::Exit;
use nf_worker::protocol::{encode, read_message, write_message, CoordMsg, WorkerMsg, PROTOCOL_VERSION};
use nf_worker::rdzv::{RdzvError, Session};

const T: Duration = Duration::from_secs(20);

/// A worker that joins, bootstraps (rank 0), heartbeats for `run`, and reports done.
fn good_worker(endpoint: &str, rank: Option<usize>, world: usize, run: Duration) -> std::thread::JoinHandle<Session> {
    let endpoint = endpoint.to_string();
    std::thread::spawn(move || {
        let s = Session::join(&endpoint, TOKEN, rank.unwrap_or(0), rank, Some(world), T).expect("join");
        if s.rank() == 0 {
            s.send_bootstrap(b"127.0.0.1:1").unwrap();
        }
        assert_eq!(s.wait_start(T).unwrap(), b"127.0.0.1:1");
        let hb = s.heartbeats(Arc::new(AtomicU64::new(1)), Duration::from_millis(50)).unwrap();
        std::thread::sleep(run);
        assert_eq!(hb.stopped(), None);
        drop(hb);
        s.done(0, "finished").unwrap();
        s
    })
}

#[test]
fn bad_peers_are_refused_and_logged_while_a_good_worker_is_assigned() {
    let (mut c, ep) = serve(1, &[]);

    // wrong token: refused with a reason
    let r = send_first(&ep, &join_msg("not-the-token", Some(0)));
    assert_eq!(r, Some(CoordMsg::Refused { reason: "wrong job token".into() }), "{}", c.dump());
    // wrong protocol version: refused
    let mut j = join_msg(TOKEN, Some(0));
    if let WorkerMsg::Join { version, .. } = &mut j {
        *version = PROTOCOL_VERSION + 7;
    }
    let r = send_first(&ep, &j);
    assert!(
        matches!(&r, Some(CoordMsg::Refused { reason }) if reason.contains("protocol version")),
        "{r:?}\n{}",
        c.dump()
    );
    // rank out of range, world mismatch
    assert!(matches!(send_first(&ep, &join_msg(TOKEN, Some(5))), Some(CoordMsg::Refused { .. })));
    let mut j = join_msg(TOKEN, None);
    if let WorkerMsg::Join { world, .. } = &mut j {
        *world = Some(8);
    }
    assert!(matches!(send_first(&ep, &j), Some(CoordMsg::Refused { reason }) if reason.contains("world of 8")));
    // Oversized, malformed and foreign frames: dropped without an answer.
    assert_bad_frames_get_no_answer(&ep);

    // ...and the job is unaffected: a correct worker is assigned and finishes it.
    let s = good_worker(&ep, Some(0), 1, Duration::from_millis(200)).join().unwrap();
    assert_eq!((s.rank(), s.world(), s.generation()), (0, 1, 0));
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());

    let log = c.stderr();
    for needle in [
        "wrong job token",
        "protocol version",
        "out of range",
        "world of 8",
        "exceeds",
        "malformed",
        "not a Join",
        "all 1 workers finished",
    ] {
        assert!(log.contains(needle), "no log line with {needle:?}\n{}", c.dump());
    }
}

#[test]
fn duplicate_rank_is_refused() {
    let (mut c, ep) = serve(2, &[]);
    let w1 = good_worker(&ep, Some(1), 2, Duration::from_millis(200));
    c.wait_stderr("1 of 2", T);
    // A second claimant of rank 1 is refused, the first keeps its seat.
    let e = Session::join(&ep, TOKEN, 1, Some(1), Some(2), T).unwrap_err();
    assert!(
        matches!(&e, RdzvError::Refused { reason, .. } if reason.contains("rank 1 is already taken")),
        "{e}\n{}",
        c.dump()
    );
    assert_eq!(e.exit(), Exit::Usage);
    let w0 = good_worker(&ep, None, 2, Duration::from_millis(200));
    assert_eq!(w0.join().unwrap().rank(), 0);
    assert_eq!(w1.join().unwrap().rank(), 1);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    assert!(c.stderr().contains("already taken"), "{}", c.dump());
}

#[test]
fn unranked_workers_get_ranks_while_an_idle_peer_waits() {
    let (mut c, ep) = serve(2, &[]);
    // A peer that connects and says nothing does not hold up the job.
    let mut idle = connect(&ep);
    let a = good_worker(&ep, None, 2, Duration::from_millis(100));
    let b = good_worker(&ep, None, 2, Duration::from_millis(100));
    let mut ranks = vec![a.join().unwrap().rank(), b.join().unwrap().rank()];
    ranks.sort();
    assert_eq!(ranks, vec![0, 1]);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    let _ = idle.write_all(b"");
}

#[test]
fn heartbeat_silence_fails_the_job_with_4_and_stops_the_others() {
    let (mut c, ep) = serve(2, &["--heartbeat-timeout-ms", "600"]);
    let silent = {
        let ep = ep.clone();
        std::thread::spawn(move || {
            let s = Session::join(&ep, TOKEN, 0, Some(0), None, T).unwrap();
            s.send_bootstrap(b"x").unwrap();
            s.wait_start(T).unwrap();
            // No heartbeats: hung, or SIGSTOPped.
            std::thread::sleep(Duration::from_secs(3));
            s
        })
    };
    let healthy = std::thread::spawn(move || {
        let s = Session::join(&ep, TOKEN, 1, Some(1), None, T).unwrap();
        s.wait_start(T).unwrap();
        let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(50)).unwrap();
        let t = Instant::now();
        while hb.stopped().is_none() && t.elapsed() < T {
            std::thread::sleep(Duration::from_millis(20));
        }
        hb.stopped()
    });
    let t = Instant::now();
    assert_eq!(c.wait_exit(T), Exit::Peer.code(), "{}", c.dump());
    assert!(t.elapsed() < Duration::from_secs(10), "took {:?}", t.elapsed());
    let reason = healthy.join().unwrap().expect("the healthy worker was told to stop");
    assert!(reason.contains("rank 0 sent no heartbeat"), "{reason}");
    assert!(c.stderr().contains("rank 0 sent no heartbeat"), "{}", c.dump());
    drop(silent.join());
}

#[test]
fn serve_restarts_when_a_worker_is_lost_and_workers_rejoin() {
    let (mut c, ep, metrics) = serve_with_metrics(2, &["--max-restarts", "1"], T);

    // Generation 0: rank 1 vanishes (its process died) after Start.
    let ep0 = ep.clone();
    let survivor = std::thread::spawn(move || {
        let s = Session::join(&ep0, TOKEN, 0, Some(0), None, T).unwrap();
        s.send_bootstrap(b"b").unwrap();
        s.wait_start(T).unwrap();
        let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(50)).unwrap();
        let t = Instant::now();
        while hb.stopped().is_none() && t.elapsed() < T {
            std::thread::sleep(Duration::from_millis(20));
        }
        (s.generation(), hb.stopped())
    });
    {
        let s = Session::join(&ep, TOKEN, 1, Some(1), None, T).unwrap();
        s.wait_start(T).unwrap();
        drop(s); // connection lost without Done
    }
    let (generation, stopped) = survivor.join().unwrap();
    assert_eq!(generation, 0);
    assert!(stopped.unwrap().contains("rank 1 lost its connection"), "{}", c.dump());

    // Generation 1: the scheduler restarted both; they rejoin and finish.
    let a = good_worker(&ep, Some(0), 2, Duration::from_millis(200));
    let b = good_worker(&ep, Some(1), 2, Duration::from_millis(200));
    assert_eq!(a.join().unwrap().generation(), 1);
    assert_eq!(b.join().unwrap().generation(), 1);

    let (code, body) = http_get(&metrics, "/metrics").unwrap();
    assert_eq!(code, 200);
    assert!(body.contains("nf_restarts_total 1"), "{body}");
    assert!(body.contains("# HELP nf_workers_alive"), "{body}");
    assert!(body.contains("nf_build_info{version="), "{body}");
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    assert!(c.stderr().contains("restart 1 of 1"), "{}", c.dump());
}

#[test]
fn a_fatal_worker_exit_code_is_the_jobs_exit_code() {
    let (mut c, ep) = serve(1, &["--max-restarts", "3"]);
    let s = Session::join(&ep, TOKEN, 0, Some(0), None, T).unwrap();
    s.send_bootstrap(b"").unwrap();
    s.wait_start(T).unwrap();
    s.done(Exit::Data.code(), "no usable data").unwrap();
    assert_eq!(c.wait_exit(T), Exit::Data.code(), "{}", c.dump());
    assert!(c.stderr().contains("not retryable"), "{}", c.dump());
}

#[test]
fn rendezvous_timeout_fails_with_4() {
    let (mut c, ep) = serve(2, &["--rdzv-timeout-ms", "400"]);
    let lonely = std::thread::spawn(move || Session::join(&ep, TOKEN, 0, None, None, T));
    assert_eq!(c.wait_exit(T), Exit::Peer.code(), "{}", c.dump());
    let e = lonely.join().unwrap().unwrap_err();
    assert!(matches!(&e, RdzvError::Stopped { reason } if reason.contains("rendezvous timed out")), "{e}");
}

#[test]
fn sigterm_waits_for_the_schedulers_workers_then_closes_and_exits_6() {
    // serve: the scheduler signals the workers itself; the coordinator sends
    // no Stop (it would race their checkpoint), waits kill_grace_ms, then closes.
    let (mut c, ep) = serve(2, &["--kill-grace-ms", "800"]);
    let ep1 = ep.clone();
    let lingering = std::thread::spawn(move || {
        let s = Session::join(&ep1, TOKEN, 1, Some(1), None, T).unwrap();
        s.wait_start(T).unwrap();
        let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(50)).unwrap();
        let t = Instant::now();
        while hb.stopped().is_none() && t.elapsed() < T {
            std::thread::sleep(Duration::from_millis(20));
        }
        (t.elapsed(), hb.stopped())
    });
    let s = Session::join(&ep, TOKEN, 0, Some(0), None, T).unwrap();
    s.send_bootstrap(b"").unwrap();
    s.wait_start(T).unwrap();
    let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(50)).unwrap();
    c.wait_stderr("Start sent to all 2 workers", T);
    let t = Instant::now();
    c.signal(libc::SIGTERM);
    c.wait_stderr("received SIGTERM", T);
    std::thread::sleep(Duration::from_millis(300));
    assert_eq!(hb.stopped(), None, "no Stop to a worker that is checkpointing");
    drop(hb);
    s.done(Exit::Preempted.code(), "checkpointed").unwrap(); // rank 0 got the scheduler's SIGTERM
    assert_eq!(c.wait_exit(T), Exit::Preempted.code(), "{}", c.dump());
    let (_, stopped) = lingering.join().unwrap();
    assert!(stopped.expect("rank 1's connection was closed").contains("lost the coordinator"));
    assert!(t.elapsed() >= Duration::from_millis(800), "{:?}", t.elapsed());
}

#[test]
fn a_killed_coordinator_is_noticed_by_its_workers() {
    let (mut c, ep) = serve(1, &[]);
    let s = Session::join(&ep, TOKEN, 0, Some(0), None, T).unwrap();
    s.send_bootstrap(b"").unwrap();
    s.wait_start(T).unwrap();
    let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(50)).unwrap();
    c.signal(libc::SIGKILL);
    c.wait_exit(T);
    let t = Instant::now();
    while hb.stopped().is_none() && t.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    let r = hb.stopped().expect("the worker noticed");
    assert!(r.contains("lost the coordinator"), "{r}");
}

#[test]
fn a_frozen_coordinator_is_noticed_by_its_workers() {
    let (c, ep) = serve(1, &[]);
    let s = Session::join(&ep, TOKEN, 0, Some(0), None, T).unwrap();
    s.send_bootstrap(b"").unwrap();
    s.wait_start(T).unwrap();
    let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(30)).unwrap();
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(hb.stopped(), None, "acks keep it alive");
    c.signal(libc::SIGSTOP);
    let t = Instant::now();
    while hb.stopped().is_none() && t.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(20));
    }
    c.signal(libc::SIGCONT);
    let r = hb.stopped().expect("the worker noticed the silence");
    assert!(r.contains("no answer"), "{r}");
}

/// Join frames sent byte by byte still parse (the server buffers partial frames).
#[test]
fn a_join_split_across_packets_is_assembled() {
    let (mut c, ep) = serve(1, &[]);
    let mut s = connect(&ep);
    s.set_nodelay(true).unwrap();
    for b in encode(&join_msg(TOKEN, Some(0))) {
        s.write_all(&[b]).unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    let m: CoordMsg = read_message(&mut s).unwrap();
    assert!(matches!(m, CoordMsg::Assign { rank: 0, world: 1, generation: 0, .. }), "{m:?}");
    write_message(&mut s, &WorkerMsg::Bootstrap { data: String::new() }).unwrap();
    assert!(matches!(read_message::<_, CoordMsg>(&mut s).unwrap(), CoordMsg::Start { .. }));
    write_message(&mut s, &WorkerMsg::Done { rank: 0, exit_code: 0, message: "ok".into() }).unwrap();
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
}

#[test]
fn job_metrics_pass_promtool_check_metrics() {
    let (_c, ep, metrics) = serve_with_metrics(1, &[], T);
    assert!(matches!(send_first(&ep, &join_msg("wrong", Some(0))), Some(CoordMsg::Refused { .. })));
    let (code, body) = http_get(&metrics, "/metrics").unwrap();
    assert_eq!(code, 200);
    assert!(body.contains("nf_rdzv_refused_total{reason=\"token\"} 1"), "{body}");
    let (ok, out) = promtool_check(&body);
    assert!(ok, "promtool check metrics failed:\n{out}\n--- metrics ---\n{body}");
}

#[test]
fn a_restarted_worker_joining_a_running_job_waits_for_the_next_generation() {
    let (mut c, ep) = serve(2, &["--heartbeat-timeout-ms", "800", "--max-restarts", "1"]);
    // Generation 0: rank 0 healthy; rank 1's node froze (connection open, no heartbeats).
    let ep0 = ep.clone();
    let survivor = std::thread::spawn(move || {
        let s = Session::join(&ep0, TOKEN, 0, Some(0), None, T).unwrap();
        s.send_bootstrap(b"g0").unwrap();
        s.wait_start(T).unwrap();
        let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(50)).unwrap();
        let t = Instant::now();
        while hb.stopped().is_none() && t.elapsed() < T {
            std::thread::sleep(Duration::from_millis(20));
        }
        hb.stopped()
    });
    let frozen = Session::join(&ep, TOKEN, 1, Some(1), None, T).unwrap();
    frozen.wait_start(T).unwrap();
    // The scheduler already restarted rank 1 elsewhere: its join is held, not refused...
    let restarted = good_worker(&ep, Some(1), 2, Duration::from_millis(200));
    c.wait_stderr("join held until generation 1 starts", T);
    // ...the frozen rank is caught by the heartbeat timeout, the survivor is stopped...
    let reason = survivor.join().unwrap().expect("rank 0 was stopped");
    assert!(reason.contains("rank 1 sent no heartbeat"), "{reason}");
    // ...and generation 1 starts with the held worker and a restarted rank 0.
    let rank0 = good_worker(&ep, Some(0), 2, Duration::from_millis(200));
    assert_eq!(restarted.join().unwrap().generation(), 1);
    assert_eq!(rank0.join().unwrap().generation(), 1);
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    drop(frozen);
}

/// Each rank reports the address its `/metrics` bound; the targets file
/// lists the ranks of this generation that reported (none when the ranks
/// are assigned), at the host they joined from where they bound every
/// interface and at the address they bound otherwise, rewritten at each
/// report; a second report and port 0 are ignored.
#[test]
fn reported_metrics_ports_become_the_prometheus_targets() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap().to_string();
    let (mut c, ep) = serve(2, &["--out-dir", &out]);
    let file = dir.path().join("prometheus-targets.json");
    let ep1 = ep.clone();
    let other = std::thread::spawn(move || {
        let s = Session::join(&ep1, TOKEN, 1, Some(1), None, T).unwrap();
        s.wait_start(T).unwrap();
        s
    });
    let s0 = Session::join(&ep, TOKEN, 0, Some(0), None, T).unwrap();
    s0.send_bootstrap(b"x").unwrap();
    s0.wait_start(T).unwrap();
    let s1 = other.join().unwrap();
    let host = nf_worker::env::local_hostname().unwrap_or_else(|| "localhost".into());
    let listed = || -> Vec<(String, String)> {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&file).unwrap_or_default()).unwrap_or_default();
        let groups = v.as_array().cloned().unwrap_or_default();
        groups.iter().map(|g| (g["labels"]["rank"].to_string(), g["targets"][0].to_string())).collect()
    };
    let wait = |want: Vec<(String, String)>| {
        let t = Instant::now();
        while listed() != want {
            assert!(t.elapsed() < T, "targets {:?}, want {want:?}\n{}", listed(), c.dump());
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    let entry = |rank: usize, target: &str| (format!("\"{rank}\""), format!("\"{target}\""));
    let addr = |a: &str| a.parse::<std::net::SocketAddr>().unwrap();
    wait(vec![]); // written when the ranks are assigned: none serves yet
    s1.reporter().metrics_addr(addr("0.0.0.0:41001")).unwrap();
    wait(vec![entry(1, &format!("{host}:41001"))]);
    s0.reporter().metrics_addr(addr("127.0.0.1:0")).unwrap();
    s0.reporter().metrics_addr(addr("127.0.0.1:41000")).unwrap();
    s1.reporter().metrics_addr(addr("0.0.0.0:41999")).unwrap();
    wait(vec![entry(0, "127.0.0.1:41000"), entry(1, &format!("{host}:41001"))]);
    c.wait_stderr("ignoring a Metrics report of 0.0.0.0:41999 from rank 1", T);
    c.wait_stderr("ignoring a Metrics report of 127.0.0.1:0 from rank 0", T);
    s0.done(0, "ok").unwrap();
    s1.done(0, "ok").unwrap();
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
}
