//! A scripted coordinator on a loopback socket plays each scenario.
use super::*;
use crate::protocol::read_message;
use std::net::TcpListener;

/// A fake coordinator: runs `script` on the first accepted connection.
fn coordinator<F>(script: F) -> (String, std::thread::JoinHandle<()>)
where
    F: FnOnce(TcpStream) + Send + 'static,
{
    let l = TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap().to_string();
    let h = std::thread::spawn(move || {
        let (s, _) = l.accept().unwrap();
        s.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
        script(s)
    });
    (addr, h)
}

fn expect_join(s: &mut TcpStream) -> WorkerMsg {
    let m: WorkerMsg = read_message(s).unwrap();
    assert!(matches!(m, WorkerMsg::Join { version: PROTOCOL_VERSION, .. }), "{m:?}");
    m
}

fn assign(s: &mut TcpStream, rank: usize, world: usize) {
    write_message(s, &CoordMsg::Assign { rank, world, generation: 3, job_id: "job".into() }).unwrap();
}

#[test]
fn join_bootstrap_start_heartbeat_done() {
    let (addr, h) = coordinator(|mut s| {
        let WorkerMsg::Join { token, local_rank, rank, world, .. } = expect_join(&mut s) else { unreachable!() };
        assert_eq!((token.as_str(), local_rank, rank, world), ("tok", 1, Some(0), Some(2)));
        assign(&mut s, 0, 2);
        let m: WorkerMsg = read_message(&mut s).unwrap();
        assert_eq!(m, WorkerMsg::Bootstrap { data: hex::encode(b"127.0.0.1:5555") });
        write_message(&mut s, &CoordMsg::Start { bootstrap: hex::encode(b"127.0.0.1:5555") }).unwrap();
        let mut steps = vec![];
        loop {
            match read_message::<_, WorkerMsg>(&mut s).unwrap() {
                WorkerMsg::Heartbeat { rank: 0, step } => {
                    steps.push(step);
                    write_message(&mut s, &CoordMsg::Ack { step }).unwrap();
                }
                WorkerMsg::Done { rank: 0, exit_code: 0, message } => {
                    assert_eq!(message, "ok");
                    break;
                }
                m => panic!("{m:?}"),
            }
        }
        assert!(steps.len() >= 2 && steps.contains(&7), "{steps:?}");
    });
    let s = Session::join(&addr, "tok", 1, Some(0), Some(2), Duration::from_secs(5)).unwrap();
    assert_eq!((s.rank(), s.world(), s.generation(), s.job_id()), (0, 2, 3, "job"));
    s.send_bootstrap(b"127.0.0.1:5555").unwrap();
    assert_eq!(s.wait_start(Duration::from_secs(5)).unwrap(), b"127.0.0.1:5555");
    let step = Arc::new(AtomicU64::new(7));
    let hb = s.heartbeats(step, Duration::from_millis(20)).unwrap();
    std::thread::sleep(Duration::from_millis(150));
    assert_eq!(hb.stopped(), None);
    assert!(matches!(s.wait_start(Duration::from_millis(1)), Err(RdzvError::ReaderTaken)));
    drop(hb);
    s.done(0, "ok").unwrap();
    h.join().unwrap();
}

#[test]
fn connecting_is_retried_until_the_coordinator_is_up() {
    // Reserve a port, free it, and bind it again a little later.
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let h = std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(300));
        let l = TcpListener::bind(("127.0.0.1", port)).unwrap();
        let (mut s, _) = l.accept().unwrap();
        expect_join(&mut s);
        assign(&mut s, 1, 2);
        std::thread::sleep(Duration::from_millis(100));
    });
    let s = Session::join(&addr, "t", 0, None, None, Duration::from_secs(5)).unwrap();
    assert_eq!(s.rank(), 1);
    assert!(matches!(s.send_bootstrap(b"x"), Err(RdzvError::NotRoot { rank: 1 })));
    h.join().unwrap();
}

#[test]
fn unreachable_coordinator_times_out_with_the_endpoint() {
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let e = Session::join(&format!("127.0.0.1:{port}"), "t", 0, None, None, Duration::from_millis(300)).unwrap_err();
    assert!(matches!(e, RdzvError::Connect { .. }), "{e}");
    assert!(e.to_string().contains(&port.to_string()));
    assert_eq!(e.exit(), Exit::Peer);
}

#[test]
fn refusal_is_reported_and_fatal() {
    let (addr, h) = coordinator(|mut s| {
        expect_join(&mut s);
        write_message(&mut s, &CoordMsg::Refused { reason: "wrong job token".into() }).unwrap();
    });
    let e = Session::join(&addr, "bad", 0, None, None, Duration::from_secs(5)).unwrap_err();
    assert!(e.to_string().contains("wrong job token"), "{e}");
    assert_eq!(e.exit(), Exit::Usage);
    h.join().unwrap();
}

#[test]
fn no_assignment_within_the_timeout() {
    let (addr, h) = coordinator(|mut s| {
        expect_join(&mut s);
        std::thread::sleep(Duration::from_millis(500));
    });
    let e = Session::join(&addr, "t", 0, None, None, Duration::from_millis(200)).unwrap_err();
    assert!(matches!(e, RdzvError::Timeout { .. }), "{e}");
    h.join().unwrap();
}

#[test]
fn assignment_contradicting_the_environment_is_refused() {
    let (addr, h) = coordinator(|mut s| {
        expect_join(&mut s);
        assign(&mut s, 1, 4);
    });
    let e = Session::join(&addr, "t", 0, Some(2), Some(4), Duration::from_secs(5)).unwrap_err();
    assert!(e.to_string().contains("rank 1 of 4"), "{e}");
    h.join().unwrap();
}

#[test]
fn stop_during_setup_and_oversized_frames() {
    let (addr, h) = coordinator(|mut s| {
        expect_join(&mut s);
        assign(&mut s, 1, 2);
        write_message(&mut s, &CoordMsg::Stop { reason: "rank 0 failed".into() }).unwrap();
    });
    let s = Session::join(&addr, "t", 0, None, None, Duration::from_secs(5)).unwrap();
    let e = s.wait_start(Duration::from_secs(5)).unwrap_err();
    assert!(matches!(&e, RdzvError::Stopped { reason } if reason == "rank 0 failed"), "{e}");
    assert_eq!(e.exit(), Exit::Stopped);
    h.join().unwrap();

    let (addr, h) = coordinator(|mut s| {
        expect_join(&mut s);
        s.write_all(&u32::MAX.to_be_bytes()).unwrap();
    });
    let e = Session::join(&addr, "t", 0, None, None, Duration::from_secs(5)).unwrap_err();
    assert!(matches!(e, RdzvError::Protocol { source: ProtocolError::TooLarge(_), .. }), "{e}");
    h.join().unwrap();
}

#[test]
fn a_frame_split_across_reads_is_reassembled() {
    let (addr, h) = coordinator(|mut s| {
        expect_join(&mut s);
        let frame = encode(&CoordMsg::Assign { rank: 0, world: 1, generation: 0, job_id: "j".into() });
        for b in frame {
            s.write_all(&[b]).unwrap();
            std::thread::sleep(Duration::from_millis(2));
        }
    });
    assert_eq!(Session::join(&addr, "t", 0, None, None, Duration::from_secs(5)).unwrap().world(), 1);
    h.join().unwrap();
}

fn running_session(script: impl FnOnce(TcpStream) + Send + 'static) -> (Session, std::thread::JoinHandle<()>) {
    let (addr, h) = coordinator(move |mut s| {
        expect_join(&mut s);
        assign(&mut s, 0, 1);
        let _: WorkerMsg = read_message(&mut s).unwrap(); // Bootstrap
        write_message(&mut s, &CoordMsg::Start { bootstrap: String::new() }).unwrap();
        script(s)
    });
    let s = Session::join(&addr, "t", 0, None, None, Duration::from_secs(5)).unwrap();
    s.send_bootstrap(b"").unwrap();
    s.wait_start(Duration::from_secs(5)).unwrap();
    (s, h)
}

fn wait_stopped(hb: &Heartbeats, within: Duration) -> String {
    let t = Instant::now();
    while t.elapsed() < within {
        if let Some(r) = hb.stopped() {
            return r;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("heartbeats not stopped within {within:?}");
}

#[test]
fn stop_message_sets_the_flag_and_calls_back() {
    let (s, h) = running_session(|mut s| {
        let _: WorkerMsg = read_message(&mut s).unwrap();
        write_message(&mut s, &CoordMsg::Stop { reason: "rank 1 exited with 4".into() }).unwrap();
        std::thread::sleep(Duration::from_millis(200));
    });
    let called = Arc::new(Mutex::new(None));
    let c = called.clone();
    let hb = s.heartbeats_with(Arc::new(AtomicU64::new(0)), Duration::from_millis(20), move |r| *c.lock().unwrap() = Some(r.to_string())).unwrap();
    let r = wait_stopped(&hb, Duration::from_secs(5));
    assert!(r.contains("rank 1 exited with 4"), "{r}");
    assert!(hb.is_stopped());
    assert_eq!(called.lock().unwrap().as_deref(), Some(r.as_str()));
    h.join().unwrap();
}

#[test]
fn closed_connection_sets_the_flag() {
    let (s, h) = running_session(drop);
    let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(20)).unwrap();
    let r = wait_stopped(&hb, Duration::from_secs(5));
    assert!(r.contains("lost the coordinator"), "{r}");
    h.join().unwrap();
}

#[test]
fn silent_coordinator_is_lost_after_the_ack_timeout() {
    // Alive to TCP but never answering (a SIGSTOPped coordinator).
    let (s, h) = running_session(|s| {
        std::thread::sleep(Duration::from_millis(1500));
        drop(s)
    });
    let t = Instant::now();
    let hb = s.heartbeats(Arc::new(AtomicU64::new(0)), Duration::from_millis(30)).unwrap();
    let r = wait_stopped(&hb, Duration::from_secs(5));
    assert!(r.contains("no answer"), "{r}");
    assert!(t.elapsed() < Duration::from_millis(1400), "{:?}", t.elapsed());
    drop(hb);
    h.join().unwrap();
}
