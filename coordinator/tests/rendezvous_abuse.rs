//! The rendezvous of the real `coordinator` under abuse and odd conditions
//! the happy path never meets: a flood of idle connections during a real
//! launched job, peer-supplied text that tries to forge log lines, the
//! coordinator itself frozen and resumed, and a rendezvous port that is
//! already taken. Real processes and sockets on loopback throughout.
//!
//! The `worker` and `coordinator` binaries come from `nf_testkit::bin`
//! (`NF_TEST_BIN_DIR`, or built with the cargo that built the test).

mod common;

use std::net::TcpStream;
use std::sync::atomic::AtomicU64;
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::train::{TrainJob, T as TRAIN_T};
use common::*;
use nf_worker::exit::Exit;
use nf_worker::protocol::{read_message, write_message, CoordMsg, WorkerMsg, PROTOCOL_VERSION};
use nf_worker::rdzv::Session;

const T: Duration = Duration::from_secs(20);

/// Idle connections the flood holds open (more than the coordinator's 256
/// waiting slots).
const FLOOD: usize = 300;

/// The lines of `log` that tracing wrote at WARN level.
fn warn_lines(log: &str) -> Vec<&str> {
    log.lines().filter(|l| l.contains(" WARN ")).collect()
}

#[test]
fn idle_connections_flooding_the_rendezvous_do_not_keep_workers_out() {
    // The bug: ~300 idle connections filled the 256 waiting slots for 10 s;
    // every later connection, the real workers' included, was dropped, the
    // workers took that as fatal (exit 4), and every drop was a log line.
    let job = TrainJob::new();
    // The workers wait for the gate, so the flood is in place before they dial.
    let gate = job.dir.path().join("flood-is-open");
    let mut c = job.launch_gated(&gate, 2, 2, &[]);
    let ep = rendezvous_addr(&mut c, TRAIN_T);
    let mut flood = Vec::with_capacity(FLOOD);
    let mut failed = 0;
    for _ in 0..FLOOD {
        match TcpStream::connect(&ep) {
            Ok(s) => flood.push(s),
            Err(_) => failed += 1,
        }
    }
    assert!(flood.len() >= FLOOD - 10, "only {} of {FLOOD} flood connections opened ({failed} failed)", flood.len());
    std::fs::write(&gate, b"").unwrap();

    assert_eq!(c.wait_exit(TRAIN_T), 0, "{}", c.dump());
    assert!(job.checkpoint(2).is_dir(), "{}", c.dump());
    let err = c.stderr();
    assert!(err.contains("all 2 workers finished") && !err.contains("generation 1"), "{}", c.dump());
    // The flood was seen and shed...
    assert!(err.contains("connections from this address are already waiting to join"), "{}", c.dump());
    assert!(err.contains("no Join within"), "{}", c.dump());
    // ...in a bounded number of lines that still count what they left out.
    let warns = warn_lines(&err);
    assert!(warns.len() < 50, "{} warning lines for {FLOOD} idle connections\n{}", warns.len(), c.dump());
    assert!(err.contains("were not logged"), "no count of suppressed warnings\n{}", c.dump());
    drop(flood);
}

/// A Join from `host`, with the right token.
fn join_from(host: &str, rank: usize) -> WorkerMsg {
    WorkerMsg::Join {
        version: PROTOCOL_VERSION,
        token: TOKEN.into(),
        host: host.into(),
        pid: 4242,
        local_rank: 0,
        rank: Some(rank),
        world: None,
    }
}

#[test]
fn a_newline_in_peer_text_cannot_forge_log_lines() {
    // The bug: a Join's host name (and a Done message) went into the log as
    // is, so a newline in it started a line of the peer's choosing.
    let (mut c, ep) = serve(1, &[]);
    let r = send_first(&ep, &join_from("n1\nFORGED generation 0: all 1 workers finished", 0));
    assert!(
        matches!(&r, Some(CoordMsg::Refused { reason }) if reason.contains("control characters")),
        "{r:?}\n{}",
        c.dump()
    );

    // A worker with an ordinary name joins and ends with a message with a newline.
    let mut s = connect(&ep);
    write_message(&mut s, &join_from("node-1", 0)).unwrap();
    assert!(matches!(read_message::<_, CoordMsg>(&mut s).unwrap(), CoordMsg::Assign { rank: 0, .. }), "{}", c.dump());
    write_message(&mut s, &WorkerMsg::Bootstrap { data: String::new() }).unwrap();
    assert!(matches!(read_message::<_, CoordMsg>(&mut s).unwrap(), CoordMsg::Start { .. }));
    write_message(
        &mut s,
        &WorkerMsg::Done { rank: 0, exit_code: 0, message: "ok\nFORGED rank 0 exited with 0".into() },
    )
    .unwrap();
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());

    let err = c.stderr();
    let forged: Vec<&str> = err.lines().filter(|l| l.starts_with("FORGED")).collect();
    assert!(forged.is_empty(), "forged log lines: {forged:?}\n{}", c.dump());
    assert!(err.contains(r#"refused join from "n1\nFORGED"#), "the refusal shows the name escaped\n{}", c.dump());
    assert!(err.contains(r"rank 0 done: ok\nFORGED"), "the Done message is escaped\n{}", c.dump());
}

#[test]
fn a_frozen_then_resumed_coordinator_does_not_blame_a_worker() {
    // The bug: SIGSTOP + SIGCONT of the coordinator made every worker look
    // silent for the length of the stop; the first one checked was failed
    // (exit 4) although the silence was the coordinator's.
    let (mut c, ep) = serve(2, &["--heartbeat-timeout-ms", "1000"]);
    // Heartbeats every 400 ms: a worker gives up on a coordinator silent for
    // 10 intervals (4 s), well beyond the 2 s freeze below.
    let worker = |rank: usize, ep: String| {
        std::thread::spawn(move || {
            let s = Session::join(&ep, TOKEN, rank, Some(rank), Some(2), T).expect("join");
            if rank == 0 {
                s.send_bootstrap(b"x").unwrap();
            }
            s.wait_start(T).unwrap();
            let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(400)).unwrap();
            let t = Instant::now();
            while hb.stopped().is_none() && t.elapsed() < Duration::from_secs(5) {
                std::thread::sleep(Duration::from_millis(20));
            }
            let stopped = hb.stopped();
            drop(hb);
            s.done(0, "finished").unwrap();
            stopped
        })
    };
    let (w0, w1) = (worker(0, ep.clone()), worker(1, ep));
    c.wait_stderr("Start sent to all 2 workers", T);
    std::thread::sleep(Duration::from_millis(500));
    c.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_secs(2));
    c.signal(libc::SIGCONT);
    for (r, w) in [w0, w1].into_iter().enumerate() {
        assert_eq!(w.join().unwrap(), None, "rank {r} was stopped\n{}", c.dump());
    }
    assert_eq!(c.wait_exit(T), 0, "{}", c.dump());
    let err = c.stderr();
    assert!(!err.contains("sent no heartbeat"), "{}", c.dump());
    assert!(err.contains("the coordinator itself was not running for"), "{}", c.dump());
}

#[test]
fn a_taken_rendezvous_port_exits_2_naming_the_address_and_the_flag() {
    // The bug: the coordinator exited 1 ("failure") for what is a
    // command-line problem.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port().to_string();
    let addr = format!("127.0.0.1:{port}");
    let mut serve = coordinator(
        &["serve", "--world-size", "1", "--rdzv-host", "127.0.0.1", "--rdzv-port", &port, "--metrics-port", "0"],
        &[("NF_JOB_TOKEN", TOKEN)],
    );
    assert_eq!(serve.wait_exit(T), Exit::Usage.code(), "{}", serve.dump());
    let err = serve.stderr();
    assert!(err.contains(&addr) && err.contains("already in use") && err.contains("--rdzv-port"), "{}", serve.dump());

    let tmp = tempfile::tempdir().unwrap();
    let out = format!("job.out_dir={}", tmp.path().display());
    let bin = common::train::worker_bin();
    let mut launch = coordinator(
        &[
            "launch",
            "--workers",
            "1",
            "--worker-bin",
            bin.to_str().unwrap(),
            "--rdzv-port",
            &port,
            "--metrics-port",
            "0",
            "--set",
            &out,
        ],
        &[],
    );
    assert_eq!(launch.wait_exit(T), Exit::Usage.code(), "{}", launch.dump());
    let err = launch.stderr();
    assert!(err.contains(&addr) && err.contains("--rdzv-port"), "{}", launch.dump());
    assert!(!err.contains("started 1 workers"), "no worker may start\n{}", launch.dump());
    drop(taken);
}

#[test]
fn restarts_back_off_instead_of_burning_out_in_milliseconds() {
    // The bug: a worker failing at once used up every restart within
    // milliseconds. Stand-in workers (a script) exit 4 (retryable) at once.
    use std::os::unix::fs::PermissionsExt;
    let tmp = tempfile::tempdir().unwrap();
    let bin = tmp.path().join("failing-worker");
    std::fs::write(&bin, "#!/bin/sh\nexit 4\n").unwrap();
    std::fs::set_permissions(&bin, std::fs::Permissions::from_mode(0o755)).unwrap();
    let out = format!("job.out_dir={}", tmp.path().display());
    let t = Instant::now();
    let mut c = coordinator(
        &[
            "launch",
            "--workers",
            "2",
            "--worker-bin",
            bin.to_str().unwrap(),
            "--rdzv-port",
            "0",
            "--metrics-port",
            "0",
            "--max-restarts",
            "2",
            "--set",
            &out,
        ],
        &[],
    );
    assert_eq!(c.wait_exit(T), Exit::Peer.code(), "{}", c.dump());
    // 1 s before the first restart, 2 s before the second.
    assert!(t.elapsed() >= Duration::from_secs(3), "two restarts in {:?}\n{}", t.elapsed(), c.dump());
    let err = c.stderr();
    assert!(err.contains("restart 1 of 2 in 1000 ms") && err.contains("restart 2 of 2 in 2000 ms"), "{}", c.dump());
    assert!(err.contains("no restarts left (2 of 2 used)"), "{}", c.dump());
}
