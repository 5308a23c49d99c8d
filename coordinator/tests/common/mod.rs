//! Fixtures of the coordinator's integration tests: the shared harness
//! (nf-testkit, re-exported), the real `coordinator` binary started with
//! its output captured, and raw rendezvous clients. On failure every
//! assertion prints the command, its stdout and stderr.
#![allow(dead_code)]

use std::io::Write;
use std::net::TcpStream;
use std::time::Duration;

pub use nf_testkit::*;
use nf_worker::protocol::{encode, read_message, CoordMsg, WorkerMsg, MAX_MESSAGE_BYTES, PROTOCOL_VERSION};

/// Real training jobs (`coordinator launch` + `worker train`) and their checkpoints.
pub mod train;

/// The job token the tests give `serve` (via `NF_JOB_TOKEN`).
pub const TOKEN: &str = "test-token-0123456789abcdef";

/// Starts `coordinator <args>` with `envs` (and `RUST_LOG=info`).
pub fn coordinator(args: &[&str], envs: &[(&str, &str)]) -> Proc {
    Proc::start(&bin("coordinator"), args, envs)
}

/// `coordinator serve --world-size N` on a loopback port it picks (port 0),
/// no metrics, plus `extra` arguments; returns it and the rendezvous
/// address it printed.
pub fn serve(world: usize, extra: &[&str]) -> (Proc, String) {
    let w = world.to_string();
    let mut args =
        vec!["serve", "--world-size", &w, "--rdzv-host", "127.0.0.1", "--rdzv-port", "0", "--metrics-port", "0"];
    args.extend_from_slice(extra);
    let mut c = coordinator(&args, &[("NF_JOB_TOKEN", TOKEN)]);
    let endpoint = rendezvous_addr(&mut c, Duration::from_secs(20));
    (c, endpoint)
}

/// The rendezvous address a `coordinator launch` or `serve` printed.
pub fn rendezvous_addr(c: &mut Proc, within: Duration) -> String {
    // port 0 cannot be taken: an "in use" here is a failure like any other
    let addr = c.listening("coordinator: rendezvous", within);
    addr.unwrap_or_else(|e| panic!("{e:?}\n{}", c.dump())).to_string()
}

/// `coordinator serve --world-size N` (rendezvous on port 0) serving job
/// metrics on a port the kernel picks, plus `extra` arguments: the
/// coordinator, the rendezvous address and the metrics address, each as it
/// printed them.
pub fn serve_with_metrics(world: usize, extra: &[&str], within: Duration) -> (Proc, String, String) {
    let w = world.to_string();
    let mut args =
        vec!["serve", "--world-size", &w, "--rdzv-host", "127.0.0.1", "--rdzv-port", "0", "--metrics-port", "any"];
    args.extend_from_slice(extra);
    let mut c = coordinator(&args, &[("NF_JOB_TOKEN", TOKEN)]);
    let ep = rendezvous_addr(&mut c, within);
    let metrics = c.listening("coordinator: metrics", within).unwrap_or_else(|e| panic!("{e:?}\n{}", c.dump()));
    (c, ep, metrics.to_string())
}

/// A valid Join for `rank` (None = let the coordinator assign).
pub fn join_msg(token: &str, rank: Option<usize>) -> WorkerMsg {
    WorkerMsg::Join {
        version: PROTOCOL_VERSION,
        token: token.into(),
        host: "test-host".into(),
        pid: 4242,
        local_rank: rank.unwrap_or(0),
        rank,
        world: None,
    }
}

/// Connects a raw client.
pub fn connect(endpoint: &str) -> TcpStream {
    let s = TcpStream::connect(endpoint).unwrap_or_else(|e| panic!("connecting to {endpoint}: {e}"));
    s.set_read_timeout(Some(Duration::from_secs(15))).unwrap();
    s.set_write_timeout(Some(Duration::from_secs(15))).unwrap();
    s
}

/// Sends raw bytes and returns what the coordinator answers: a message, or
/// `None` if it just closed the connection.
pub fn send_raw(endpoint: &str, bytes: &[u8]) -> Option<CoordMsg> {
    let mut s = connect(endpoint);
    let _ = s.write_all(bytes);
    read_message::<_, CoordMsg>(&mut s).ok()
}

/// Sends one message as a client's first frame and returns the answer.
pub fn send_first(endpoint: &str, msg: &WorkerMsg) -> Option<CoordMsg> {
    send_raw(endpoint, &encode(msg))
}

/// Frames a hostile or confused client sends first, each of which the
/// coordinator must drop without an answer: an oversized length prefix, garbage
/// with a plausible length, raw HTTP, and a valid frame that is not a Join.
pub fn assert_bad_frames_get_no_answer(endpoint: &str) {
    let mut big = ((MAX_MESSAGE_BYTES + 1) as u32).to_be_bytes().to_vec();
    big.extend_from_slice(&[b'{'; 64]);
    assert_eq!(send_raw(endpoint, &big), None, "oversized frame");
    let mut garbage = 9u32.to_be_bytes().to_vec();
    garbage.extend_from_slice(b"\x00\xffnot json");
    assert_eq!(send_raw(endpoint, &garbage), None, "garbage");
    assert_eq!(send_raw(endpoint, b"GET / HTTP/1.1\r\nHost: x\r\n\r\n"), None, "raw HTTP");
    assert_eq!(
        send_first(endpoint, &WorkerMsg::Heartbeat { rank: 0, step: 1 }),
        None,
        "a first frame that is not a Join"
    );
}
