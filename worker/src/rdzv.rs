//! The worker's side of rendezvous and supervision: join the coordinator,
//! learn this rank, exchange the collective bootstrap, heartbeat, report done.
//!
//! ```text
//! let s = Session::join_env(&env, rdzv_timeout)?;   // Join → Assign{rank, world, generation}
//! let bootstrap = if s.rank() == 0 {
//!     let root = TcpRoot::bind(..)?;                 // or the NCCL unique id
//!     s.send_bootstrap(root_addr.as_bytes())?;       // Bootstrap → Start to every rank
//!     s.wait_start(t)?                               // rank 0 gets its own bytes back
//! } else { s.wait_start(t)? };
//! let hb = s.heartbeats(step.clone(), interval)?;    // start right after Start: the
//! ... train, checking hb.is_stopped() each step      // coordinator's clock runs from there
//! drop(hb);
//! s.done(exit_code, "message")?;
//! ```
//!
//! Joining is retried until the rendezvous timeout while the failure is the
//! transport's and comes before the coordinator answered: a refused
//! connection, an unresolvable name, or a connection the coordinator closes
//! without a word (it may be starting, restarting, or shedding a flood of
//! idle connections). Attempts are spaced by [`retry_delay`], exponential
//! with deterministic jitter, so the workers of a job do not retry in lock
//! step. An answer is final: `Refused` (a bad token, a taken rank) is fatal
//! and never retried.
//!
//! Blocking std sockets with a timeout on every read and write; message
//! sizes are bounded by the protocol ([`MAX_MESSAGE_BYTES`]). The heartbeat
//! thread also watches the connection: a `Stop`, a closed connection, or no
//! word from the coordinator for [`LOST_AFTER_INTERVALS`] heartbeat intervals
//! (each heartbeat is answered with `Ack`) sets the stop flag, so the training
//! loop exits with [`Exit::Stopped`] instead of hanging on a dead job.

use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use thiserror::Error;

use crate::env::LaunchEnv;
use crate::exit::Exit;
use crate::protocol::{
    decode_payload, encode, write_message, CoordMsg, ProtocolError, WorkerMsg, MAX_MESSAGE_BYTES, PROTOCOL_VERSION,
};

/// Deadline of one socket write: a coordinator that cannot take a few bytes
/// in this long is gone.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(10);

/// A worker that hears nothing from the coordinator (no `Ack`, no other
/// message) for this many heartbeat intervals considers it lost. torchrun's
/// c10d rendezvous declares a node dead after 3 missed keep-alives; we are
/// more patient because a stop costs a restart from the last checkpoint.
pub const LOST_AFTER_INTERVALS: u32 = 10;

/// Longest connect attempt before retrying (a SYN to a host that is not up yet).
const CONNECT_ATTEMPT: Duration = Duration::from_secs(2);
/// Back-off between join attempts: the first waits about this long, each
/// later one about twice the one before...
pub const RETRY_FIRST: Duration = Duration::from_millis(50);
/// ...up to about this: a coordinator that sheds idle connections after a
/// few seconds (`JOIN_FRAME_TIMEOUT` there) is retried several times within it.
pub const RETRY_MAX: Duration = Duration::from_secs(1);
/// Longest `Done` message text we send (the frame limit bounds it anyway).
const MAX_DONE_MESSAGE: usize = 4096;

#[derive(Debug, Error)]
pub enum RdzvError {
    #[error("no rendezvous endpoint: set NF_RDZV_ENDPOINT=host:port")]
    NoEndpoint,
    #[error("no job token: set NF_JOB_TOKEN to the token the coordinator printed")]
    NoToken,
    #[error(
        "could not join the coordinator at {endpoint}: {attempts} attempts in {waited:?}, the last failed with: {last}"
    )]
    Connect { endpoint: String, waited: Duration, attempts: u32, last: String },
    #[error("the coordinator at {endpoint} refused this worker: {reason}")]
    Refused { endpoint: String, reason: String },
    #[error("the coordinator stopped the job: {reason}")]
    Stopped { reason: String },
    #[error("timed out after {waited:?} waiting for {what} from the coordinator at {endpoint}")]
    Timeout { what: &'static str, endpoint: String, waited: Duration },
    #[error("coordinator at {endpoint}: {source}")]
    Protocol { endpoint: String, source: ProtocolError },
    #[error("coordinator at {endpoint} sent {got} while this worker waited for {expected}")]
    Unexpected { endpoint: String, expected: &'static str, got: String },
    #[error("only rank 0 sends the bootstrap; this is rank {rank}")]
    NotRoot { rank: usize },
    #[error("a bootstrap of {len} bytes does not fit a {MAX_MESSAGE_BYTES}-byte message")]
    BootstrapTooLarge { len: usize },
    #[error("the heartbeat thread owns the connection's reading side; call wait_start before heartbeats")]
    ReaderTaken,
}

impl RdzvError {
    /// The worker's exit code for this error: a refusal (wrong token or
    /// version, rank taken) is a setup error that recurs; a lost or stopping
    /// coordinator is [`Exit::Stopped`]; an unreachable or misbehaving one is
    /// a peer failure.
    pub fn exit(&self) -> Exit {
        match self {
            RdzvError::NoEndpoint | RdzvError::NoToken | RdzvError::Refused { .. } => Exit::Usage,
            RdzvError::Stopped { .. } => Exit::Stopped,
            RdzvError::Connect { .. }
            | RdzvError::Timeout { .. }
            | RdzvError::Protocol { .. }
            | RdzvError::Unexpected { .. } => Exit::Peer,
            RdzvError::NotRoot { .. } | RdzvError::BootstrapTooLarge { .. } | RdzvError::ReaderTaken => Exit::Failure,
        }
    }
}

/// Reads whole frames from a stream with deadlines. Bytes are buffered
/// until a frame is complete, so a read that times out mid-frame loses
/// nothing; the length is checked before the payload is buffered.
struct FrameReader {
    stream: TcpStream,
    buf: Vec<u8>,
}

impl FrameReader {
    fn new(stream: TcpStream) -> Self {
        Self { stream, buf: Vec::new() }
    }

    fn parse(&mut self) -> Result<Option<CoordMsg>, ProtocolError> {
        if self.buf.len() < 4 {
            return Ok(None);
        }
        let len = u32::from_be_bytes([self.buf[0], self.buf[1], self.buf[2], self.buf[3]]) as usize;
        if len > MAX_MESSAGE_BYTES {
            return Err(ProtocolError::TooLarge(len));
        }
        if self.buf.len() < 4 + len {
            return Ok(None);
        }
        let msg = decode_payload(&self.buf[4..4 + len]);
        self.buf.drain(..4 + len);
        msg.map(Some)
    }

    /// The next message, or `None` once `deadline` passes.
    fn next(&mut self, deadline: Instant) -> Result<Option<CoordMsg>, ProtocolError> {
        let mut chunk = [0u8; 4096];
        loop {
            if let Some(m) = self.parse()? {
                return Ok(Some(m));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            self.stream.set_read_timeout(Some((deadline - now).max(Duration::from_millis(1))))?;
            match self.stream.read(&mut chunk) {
                Ok(0) => return Err(ProtocolError::Closed),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut | std::io::ErrorKind::Interrupted
                    ) => {}
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::ConnectionAborted
                    ) =>
                {
                    return Err(ProtocolError::Closed)
                }
                Err(e) => return Err(e.into()),
            }
        }
    }
}

/// What the session and its heartbeat thread share.
struct Shared {
    endpoint: String,
    rank: usize,
    writer: Mutex<TcpStream>,
    /// Set by `done`: the connection closing after it is expected.
    closing: AtomicBool,
}

impl Shared {
    fn send(&self, msg: &WorkerMsg) -> Result<(), RdzvError> {
        let frame = encode(msg);
        let mut w = self.writer.lock().unwrap_or_else(|p| p.into_inner());
        w.write_all(&frame)
            .and_then(|_| w.flush())
            .map_err(|e| RdzvError::Protocol { endpoint: self.endpoint.clone(), source: e.into() })
    }
}

/// A worker's membership in one generation of the job.
pub struct Session {
    shared: Arc<Shared>,
    reader: Mutex<Option<FrameReader>>,
    world: usize,
    generation: u64,
    job_id: String,
}

impl std::fmt::Debug for Session {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Session")
            .field("endpoint", &self.shared.endpoint)
            .field("rank", &self.shared.rank)
            .field("world", &self.world)
            .field("generation", &self.generation)
            .field("job_id", &self.job_id)
            .finish()
    }
}

/// The pause before join attempt `attempt + 1` (0-based): [`RETRY_FIRST`]
/// doubled per attempt up to [`RETRY_MAX`], then scaled into its upper half
/// by a jitter drawn from `(seed, attempt)` (the pid: workers spread out,
/// and a test can predict the schedule).
pub fn retry_delay(attempt: u32, seed: u64) -> Duration {
    let cap = RETRY_FIRST.saturating_mul(1u32.checked_shl(attempt).unwrap_or(u32::MAX)).min(RETRY_MAX);
    // splitmix64 of (seed, attempt): a uniform fraction in [0, 1).
    let mut z = seed ^ u64::from(attempt).wrapping_mul(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    let fraction = (z >> 11) as f64 / (1u64 << 53) as f64;
    cap.mul_f64(0.5 + 0.5 * fraction)
}

/// Why one join attempt did not get an answer.
enum Attempt {
    /// A transport failure before the coordinator answered: try again.
    Retry(String),
    /// Anything else ends the join.
    Fatal(RdzvError),
}

/// A connection to one of `endpoint`'s addresses (an attempt for each,
/// each at most [`CONNECT_ATTEMPT`]).
fn connect_once(endpoint: &str, deadline: Instant) -> Result<TcpStream, String> {
    let addrs: Vec<SocketAddr> =
        endpoint.to_socket_addrs().map_err(|e| format!("resolving {endpoint}: {e}"))?.collect();
    let mut last = format!("{endpoint} resolved to no address");
    for addr in addrs {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            break;
        }
        match TcpStream::connect_timeout(&addr, left.min(CONNECT_ATTEMPT)) {
            Ok(s) => return Ok(s),
            Err(e) => last = format!("connecting to {addr}: {e}"),
        }
    }
    Err(last)
}

impl Session {
    /// Joins the coordinator at `endpoint` (`host:port`) with the job token,
    /// then waits for this worker's `Assign` (sent once the whole world has
    /// joined). Connecting is retried until `timeout`; the whole call,
    /// including waiting for the other ranks, ends by `timeout`.
    pub fn join(
        endpoint: &str,
        token: &str,
        local_rank: usize,
        rank_hint: Option<usize>,
        world_hint: Option<usize>,
        timeout: Duration,
    ) -> Result<Session, RdzvError> {
        let host = crate::env::local_hostname().unwrap_or_else(|| "localhost".into());
        Self::join_as(endpoint, token, &host, local_rank, rank_hint, world_hint, timeout)
    }

    /// [`join`](Self::join) with everything taken from the detected launch
    /// environment (endpoint, token, host, local rank, rank and world hints).
    pub fn join_env(env: &LaunchEnv, timeout: Duration) -> Result<Session, RdzvError> {
        let endpoint = env.rdzv_endpoint.as_deref().ok_or(RdzvError::NoEndpoint)?;
        let token = env.job_token.as_deref().ok_or(RdzvError::NoToken)?;
        Self::join_as(endpoint, token, &env.host, env.local_rank, env.rank, env.world, timeout)
    }

    fn join_as(
        endpoint: &str,
        token: &str,
        host: &str,
        local_rank: usize,
        rank_hint: Option<usize>,
        world_hint: Option<usize>,
        timeout: Duration,
    ) -> Result<Session, RdzvError> {
        let started = Instant::now();
        let deadline = started + timeout;
        let join = WorkerMsg::Join {
            version: PROTOCOL_VERSION,
            token: token.to_string(),
            host: host.to_string(),
            pid: std::process::id(),
            local_rank,
            rank: rank_hint,
            world: world_hint,
        };
        let seed = (u64::from(std::process::id()) << 16) ^ local_rank as u64;
        let mut attempts = 0u32;
        let (writer, reader, msg) = loop {
            attempts += 1;
            let last = match Self::join_once(endpoint, &join, started, deadline) {
                Ok(answer) => break answer,
                Err(Attempt::Fatal(e)) => return Err(e),
                Err(Attempt::Retry(why)) => why,
            };
            let pause = retry_delay(attempts - 1, seed);
            let now = Instant::now();
            if now + pause >= deadline {
                return Err(RdzvError::Connect {
                    endpoint: endpoint.to_string(),
                    waited: now - started,
                    attempts,
                    last,
                });
            }
            tracing::debug!(
                "joining the coordinator at {endpoint}: attempt {attempts} failed ({last}); retrying in {pause:?}"
            );
            std::thread::sleep(pause);
        };
        let (rank, world, generation, job_id) = match msg {
            CoordMsg::Assign { rank, world, generation, job_id } => (rank, world, generation, job_id),
            CoordMsg::Refused { reason } => return Err(RdzvError::Refused { endpoint: endpoint.into(), reason }),
            CoordMsg::Stop { reason } => return Err(RdzvError::Stopped { reason }),
            other => {
                return Err(RdzvError::Unexpected {
                    endpoint: endpoint.into(),
                    expected: "Assign",
                    got: format!("{other:?}"),
                })
            }
        };
        let bad_assign = |why: String| RdzvError::Unexpected {
            endpoint: endpoint.into(),
            expected: "a consistent Assign",
            got: why,
        };
        if world == 0 || rank >= world {
            return Err(bad_assign(format!("rank {rank} of world {world}")));
        }
        if rank_hint.is_some_and(|r| r != rank) || world_hint.is_some_and(|w| w != world) {
            return Err(bad_assign(format!(
                "rank {rank} of {world}, but this worker's environment says rank {rank_hint:?} of {world_hint:?}"
            )));
        }
        let shared = Arc::new(Shared {
            endpoint: endpoint.to_string(),
            rank,
            writer: Mutex::new(writer),
            closing: AtomicBool::new(false),
        });
        Ok(Session { shared, reader: Mutex::new(Some(reader)), world, generation, job_id })
    }

    /// One attempt: connect, send `join`, wait for the first answer (until
    /// `deadline`: the other ranks may take a while to join).
    fn join_once(
        endpoint: &str,
        join: &WorkerMsg,
        started: Instant,
        deadline: Instant,
    ) -> Result<(TcpStream, FrameReader, CoordMsg), Attempt> {
        let stream = connect_once(endpoint, deadline).map_err(Attempt::Retry)?;
        let transport = |what: &str, e: &dyn std::fmt::Display| Attempt::Retry(format!("{what}: {e}"));
        stream.set_nodelay(true).map_err(|e| transport("setting TCP_NODELAY", &e))?;
        stream.set_write_timeout(Some(WRITE_TIMEOUT)).map_err(|e| transport("setting the write timeout", &e))?;
        let mut writer = stream.try_clone().map_err(|e| transport("cloning the socket", &e))?;
        // A write that fails (reset, broken pipe) means the coordinator closed
        // the connection before reading the Join.
        write_message(&mut writer, join).map_err(|e| transport("sending the Join", &e))?;
        let mut reader = FrameReader::new(stream);
        match reader.next(deadline) {
            Ok(Some(msg)) => Ok((writer, reader, msg)),
            Ok(None) => Err(Attempt::Fatal(RdzvError::Timeout {
                what: "a rank assignment (are all workers up?)",
                endpoint: endpoint.into(),
                waited: started.elapsed(),
            })),
            Err(ProtocolError::Closed) => {
                Err(Attempt::Retry("the coordinator closed the connection before answering the Join".into()))
            }
            Err(ProtocolError::Io(e)) => Err(transport("waiting for the answer to the Join", &e)),
            Err(e) => Err(Attempt::Fatal(RdzvError::Protocol { endpoint: endpoint.to_string(), source: e })),
        }
    }

    /// This worker's global rank in the current generation.
    pub fn rank(&self) -> usize {
        self.shared.rank
    }

    pub fn world(&self) -> usize {
        self.world
    }

    /// The job's generation: 0 at first, +1 on every restart.
    pub fn generation(&self) -> u64 {
        self.generation
    }

    /// The coordinator's job id (metrics label, log headers).
    pub fn job_id(&self) -> &str {
        &self.job_id
    }

    pub fn endpoint(&self) -> &str {
        &self.shared.endpoint
    }

    /// Rank 0 only: hands the collective's bootstrap (the TCP root's
    /// `host:port`, or the NCCL unique id) to the coordinator, which relays
    /// it to every rank as `Start`.
    pub fn send_bootstrap(&self, bytes: &[u8]) -> Result<(), RdzvError> {
        if self.rank() != 0 {
            return Err(RdzvError::NotRoot { rank: self.rank() });
        }
        // hex doubles the size; leave room for the JSON around it
        if bytes.len() * 2 + 64 > MAX_MESSAGE_BYTES {
            return Err(RdzvError::BootstrapTooLarge { len: bytes.len() });
        }
        self.shared.send(&WorkerMsg::Bootstrap { data: hex::encode(bytes) })
    }

    /// Waits for `Start` and returns the bootstrap bytes (rank 0 gets its
    /// own back). A `Stop` here means another worker failed during setup.
    pub fn wait_start(&self, timeout: Duration) -> Result<Vec<u8>, RdzvError> {
        let started = Instant::now();
        let deadline = started + timeout;
        let endpoint = &self.shared.endpoint;
        let mut guard = self.reader.lock().unwrap_or_else(|p| p.into_inner());
        let reader = guard.as_mut().ok_or(RdzvError::ReaderTaken)?;
        loop {
            match reader.next(deadline).map_err(|source| RdzvError::Protocol { endpoint: endpoint.clone(), source })? {
                None => {
                    return Err(RdzvError::Timeout {
                        what: "Start (rank 0's bootstrap)",
                        endpoint: endpoint.clone(),
                        waited: started.elapsed(),
                    })
                }
                Some(CoordMsg::Start { bootstrap }) => {
                    return hex::decode(&bootstrap).map_err(|e| RdzvError::Unexpected {
                        endpoint: endpoint.clone(),
                        expected: "a hex bootstrap",
                        got: format!("{bootstrap:?} ({e})"),
                    })
                }
                Some(CoordMsg::Stop { reason }) => return Err(RdzvError::Stopped { reason }),
                Some(CoordMsg::Ack { .. }) => {}
                Some(other) => {
                    return Err(RdzvError::Unexpected {
                        endpoint: endpoint.clone(),
                        expected: "Start",
                        got: format!("{other:?}"),
                    })
                }
            }
        }
    }

    /// Starts the heartbeat thread: `Heartbeat{rank, step}` every `interval`
    /// (`step` is the trainer's step counter), and watching the connection
    /// for `Stop`, closure, or silence. Start it right after [`wait_start`]:
    /// the coordinator's heartbeat timeout runs from `Start`.
    ///
    /// [`wait_start`]: Self::wait_start
    pub fn heartbeats(&self, step: Arc<AtomicU64>, interval: Duration) -> Result<Heartbeats, RdzvError> {
        self.heartbeats_with(step, interval, |_| {})
    }

    /// [`heartbeats`](Self::heartbeats), calling `on_stop(reason)` once from
    /// the heartbeat thread when the job must stop (e.g. to set the
    /// trainer's stop flag).
    pub fn heartbeats_with(
        &self,
        step: Arc<AtomicU64>,
        interval: Duration,
        on_stop: impl Fn(&str) + Send + 'static,
    ) -> Result<Heartbeats, RdzvError> {
        let reader = self.reader.lock().unwrap_or_else(|p| p.into_inner()).take().ok_or(RdzvError::ReaderTaken)?;
        let interval = interval.max(Duration::from_millis(1));
        let flag = Arc::new(StopState { stopped: AtomicBool::new(false), reason: Mutex::new(None) });
        let quit = Arc::new(AtomicBool::new(false));
        let (shared, f, q) = (self.shared.clone(), flag.clone(), quit.clone());
        let handle = std::thread::Builder::new()
            .name(format!("heartbeat-r{}", self.rank()))
            .spawn(move || heartbeat_loop(shared, reader, step, interval, f, q, on_stop))
            .map_err(|e| RdzvError::Protocol { endpoint: self.shared.endpoint.clone(), source: e.into() })?;
        Ok(Heartbeats { flag, quit, handle: Some(handle) })
    }

    /// A handle the trainer uses to report what it bound
    /// ([`Reporter::metrics_addr`]); it shares this session's connection.
    pub fn reporter(&self) -> Reporter {
        Reporter { shared: self.shared.clone() }
    }

    /// Reports the end of this worker's run (`exit_code` as in [`Exit`]) and
    /// closes the connection. The coordinator finishes the job when every
    /// rank is done with 0.
    pub fn done(&self, exit_code: i32, message: &str) -> Result<(), RdzvError> {
        self.shared.closing.store(true, Ordering::SeqCst);
        let mut message = message.to_string();
        if message.len() > MAX_DONE_MESSAGE {
            let mut cut = MAX_DONE_MESSAGE;
            while !message.is_char_boundary(cut) {
                cut -= 1;
            }
            message.truncate(cut);
        }
        let r = self.shared.send(&WorkerMsg::Done { rank: self.rank(), exit_code, message });
        let _ = self.shared.writer.lock().unwrap_or_else(|p| p.into_inner()).shutdown(Shutdown::Write);
        r
    }
}

/// Reports to the coordinator from wherever the trainer runs (a clone of
/// the session's writer: messages are framed whole under its lock).
#[derive(Clone)]
pub struct Reporter {
    shared: Arc<Shared>,
}

impl std::fmt::Debug for Reporter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Reporter").field("endpoint", &self.shared.endpoint).field("rank", &self.shared.rank).finish()
    }
}

impl Reporter {
    /// The address this rank's `/metrics` bound: the coordinator lists it in
    /// its Prometheus targets file (`metrics.port = "any"` included).
    pub fn metrics_addr(&self, addr: SocketAddr) -> Result<(), RdzvError> {
        self.shared.send(&WorkerMsg::Metrics { rank: self.shared.rank, addr })
    }
}

struct StopState {
    stopped: AtomicBool,
    reason: Mutex<Option<String>>,
}

impl StopState {
    /// Records the first reason only; returns whether this call set it.
    fn set(&self, reason: String) -> bool {
        let mut r = self.reason.lock().unwrap_or_else(|p| p.into_inner());
        if r.is_some() {
            return false;
        }
        *r = Some(reason);
        self.stopped.store(true, Ordering::SeqCst);
        true
    }
}

/// The running heartbeat thread; stops (and joins it) when dropped.
pub struct Heartbeats {
    flag: Arc<StopState>,
    quit: Arc<AtomicBool>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Heartbeats {
    /// Why the job must stop (the coordinator said so, or it is gone);
    /// `None` while all is well. The training loop then exits with
    /// [`Exit::Stopped`].
    pub fn stopped(&self) -> Option<String> {
        self.flag.reason.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// A cheap check for every step.
    pub fn is_stopped(&self) -> bool {
        self.flag.stopped.load(Ordering::SeqCst)
    }
}

impl Drop for Heartbeats {
    fn drop(&mut self) {
        self.quit.store(true, Ordering::SeqCst);
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

/// How long the thread sleeps at most before looking at `quit` again.
const QUIT_POLL: Duration = Duration::from_millis(50);

fn heartbeat_loop(
    shared: Arc<Shared>,
    mut reader: FrameReader,
    step: Arc<AtomicU64>,
    interval: Duration,
    flag: Arc<StopState>,
    quit: Arc<AtomicBool>,
    on_stop: impl Fn(&str),
) {
    let lost_after = interval * LOST_AFTER_INTERVALS;
    let mut last_heard = Instant::now();
    let stop = |reason: String| {
        if flag.set(reason.clone()) {
            on_stop(&reason);
        }
    };
    let quitting = || quit.load(Ordering::SeqCst) || shared.closing.load(Ordering::SeqCst);
    while !quitting() {
        if let Err(e) = shared.send(&WorkerMsg::Heartbeat { rank: shared.rank, step: step.load(Ordering::Relaxed) }) {
            if !quitting() {
                stop(format!("lost the coordinator: {e}"));
            }
            return;
        }
        let next_beat = Instant::now() + interval;
        loop {
            if quitting() {
                return;
            }
            let now = Instant::now();
            if now >= next_beat {
                break;
            }
            match reader.next(next_beat.min(now + QUIT_POLL)) {
                Ok(None) => {}
                Ok(Some(msg)) => {
                    last_heard = Instant::now();
                    match msg {
                        CoordMsg::Stop { reason } => {
                            stop(format!("the coordinator stopped the job: {reason}"));
                            return;
                        }
                        CoordMsg::Ack { .. } => {}
                        other => tracing::warn!(
                            rank = shared.rank,
                            "ignoring unexpected message from the coordinator: {other:?}"
                        ),
                    }
                }
                Err(ProtocolError::Closed) => {
                    if !quitting() {
                        stop(format!("lost the coordinator at {}: connection closed", shared.endpoint));
                    }
                    return;
                }
                Err(e) => {
                    if !quitting() {
                        stop(format!("lost the coordinator at {}: {e}", shared.endpoint));
                    }
                    return;
                }
            }
        }
        if last_heard.elapsed() > lost_after {
            stop(format!(
                "lost the coordinator at {}: no answer for {:?} ({LOST_AFTER_INTERVALS} heartbeat intervals)",
                shared.endpoint,
                last_heard.elapsed()
            ));
            return;
        }
    }
}

#[cfg(test)]
#[path = "rdzv_tests.rs"]
mod tests;
