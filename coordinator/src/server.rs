//! The rendezvous TCP server: accepts connections, reads size-limited
//! frames, and turns them into [`ConnEvent`]s for the job driver; writes
//! what the driver sends back.
//!
//! A connection must send a `Join` as its first message within
//! [`JOIN_FRAME_TIMEOUT`]; a frame over [`MAX_MESSAGE_BYTES`], bytes that do
//! not decode, or any other first message drop the peer with a log line and
//! never reach the driver, so the job is unaffected. At most
//! [`MAX_UNJOINED`] connections may be waiting to send their `Join`, and at
//! most [`MAX_UNJOINED_PER_PEER`] from one address; a connection over a
//! limit is closed at once (a worker retries with back-off), so idle
//! connections can hold the slots for a few seconds only. The warnings of
//! a flood are rate-limited ([`RateLimitedLog`]): one line per kind per
//! second, with the count of those not logged. Peer-supplied text reaches
//! the log escaped ([`escape_control`]). Admission itself (token, version,
//! host, ranks) is the driver's, through [`crate::admission::admit`].

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use nf_worker::protocol::{decode_payload, encode, CoordMsg, ProtocolError, WorkerMsg, MAX_MESSAGE_BYTES};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;

use crate::admission::{escape_control, ConnId, JoinRequest};
use crate::limits::{RateLimitedLog, UnjoinedLimits, UnjoinedPermit, WARN_INTERVAL};
pub use crate::limits::{MAX_UNJOINED, MAX_UNJOINED_PER_PEER};

/// A peer has this long after connecting to send its `Join`. A worker
/// writes its Join (a few hundred bytes) right after connecting, so it needs
/// milliseconds; 3 s leaves room for a loaded host or a slow link, while an
/// idle connection holds its slot only briefly (it was 10 s: about 300 idle
/// connections then kept every worker out). A worker that misses it retries.
pub const JOIN_FRAME_TIMEOUT: Duration = Duration::from_secs(3);
/// Deadline of one frame write to a worker; a worker that does not take a
/// few bytes in this long is hung, and its heartbeat timeout will tell.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(10);

/// What the driver tells a connection.
#[derive(Debug)]
pub enum Outgoing {
    Msg(CoordMsg),
    /// Flush and close.
    Close,
}

/// What a connection tells the driver.
#[derive(Debug)]
pub enum ConnEvent {
    /// A well-formed `Join` arrived; `tx` talks back to this peer.
    Joined { conn: ConnId, peer: SocketAddr, req: JoinRequest, tx: mpsc::UnboundedSender<Outgoing> },
    /// A later message from a joined peer.
    Message { conn: ConnId, msg: WorkerMsg },
    /// A joined peer's connection ended (closed, reset, malformed frame).
    Disconnected { conn: ConnId, reason: String },
}

/// Binds the rendezvous listener (port 0 picks a free port).
pub async fn bind(addr: &str) -> std::io::Result<TcpListener> {
    TcpListener::bind(addr).await
}

/// Accepts connections forever, one task each.
pub fn spawn_acceptor<E: From<ConnEvent> + Send + 'static>(listener: TcpListener, events: mpsc::UnboundedSender<E>) {
    let next_id = Arc::new(AtomicU64::new(1));
    let limits = UnjoinedLimits::new(MAX_UNJOINED, MAX_UNJOINED_PER_PEER);
    let log = RateLimitedLog::default();
    let flusher = log.clone();
    let flush_events = events.clone();
    tokio::spawn(async move {
        // Reports the warnings a flood had suppressed once it stops.
        let mut every = tokio::time::interval(WARN_INTERVAL);
        while !flush_events.is_closed() {
            every.tick().await;
            flusher.flush();
        }
    });
    tokio::spawn(async move {
        loop {
            let (stream, peer) = match listener.accept().await {
                Ok(x) => x,
                Err(e) => {
                    // EMFILE and the like: they pass, and must not spin.
                    log.warn("accept", || format!("rendezvous accept: {e}"));
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            };
            let permit = match limits.acquire(peer.ip()) {
                Ok(p) => p,
                Err(hit) => {
                    log.warn(hit.key(), || format!("dropping rendezvous peer {peer}: {hit}"));
                    continue;
                }
            };
            let conn = next_id.fetch_add(1, Ordering::Relaxed);
            let (events, log) = (events.clone(), log.clone());
            tokio::spawn(async move {
                serve(stream, peer, conn, events, permit, log).await;
            });
        }
    });
}

/// Takes one complete frame off the front of `buf`, if there is one.
fn take_frame(buf: &mut Vec<u8>) -> Result<Option<WorkerMsg>, ProtocolError> {
    if buf.len() < 4 {
        return Ok(None);
    }
    let len = u32::from_be_bytes([buf[0], buf[1], buf[2], buf[3]]) as usize;
    if len > MAX_MESSAGE_BYTES {
        return Err(ProtocolError::TooLarge(len));
    }
    if buf.len() < 4 + len {
        return Ok(None);
    }
    let msg = decode_payload(&buf[4..4 + len]);
    buf.drain(..4 + len);
    msg.map(Some)
}

/// One connection: reads frames (cancel-safe: bytes are buffered here) and
/// writes the driver's messages, in one task.
async fn serve<E: From<ConnEvent>>(
    mut stream: TcpStream,
    peer: SocketAddr,
    conn: ConnId,
    events: mpsc::UnboundedSender<E>,
    permit: UnjoinedPermit,
    log: RateLimitedLog,
) {
    let _ = stream.set_nodelay(true);
    let (tx, mut rx) = mpsc::unbounded_channel::<Outgoing>();
    let mut tx = Some(tx);
    let mut permit = Some(permit);
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = vec![0u8; 8192];
    let join_deadline = tokio::time::Instant::now() + JOIN_FRAME_TIMEOUT;
    let joined = |tx: &Option<mpsc::UnboundedSender<Outgoing>>| tx.is_none();
    loop {
        // Every complete frame in the buffer first.
        loop {
            match take_frame(&mut buf) {
                Ok(None) => break,
                Ok(Some(msg)) => {
                    if let Some(t) = tx.take() {
                        let Some(req) = JoinRequest::from_msg(msg.clone()) else {
                            log.warn("not-a-join", || {
                                format!("dropping rendezvous peer {peer}: first message was not a Join: {}", kind(&msg))
                            });
                            return;
                        };
                        permit.take();
                        if events.send(ConnEvent::Joined { conn, peer, req, tx: t }.into()).is_err() {
                            return;
                        }
                    } else if events.send(ConnEvent::Message { conn, msg }.into()).is_err() {
                        return;
                    }
                }
                Err(e) => {
                    // A decoder's message may quote the peer's bytes.
                    let reason = format!("dropping rendezvous peer: {}", escape_control(&e.to_string()));
                    if joined(&tx) {
                        tracing::warn!(%peer, "{reason}");
                        let _ = events.send(ConnEvent::Disconnected { conn, reason }.into());
                    } else {
                        log.warn(protocol_error_kind(&e), || format!("{reason} (peer {peer})"));
                    }
                    return;
                }
            }
        }
        tokio::select! {
            r = stream.read(&mut chunk) => match r {
                Ok(0) | Err(_) if !joined(&tx) => {
                    tracing::debug!(%peer, "rendezvous peer closed before joining");
                    return;
                }
                Ok(0) => {
                    let _ = events.send(ConnEvent::Disconnected { conn, reason: "connection closed".into() }.into());
                    return;
                }
                Err(e) => {
                    let _ = events.send(ConnEvent::Disconnected { conn, reason: format!("connection error: {e}") }.into());
                    return;
                }
                Ok(n) => buf.extend_from_slice(&chunk[..n]),
            },
            out = rx.recv(), if joined(&tx) => match out {
                Some(Outgoing::Msg(m)) => {
                    match tokio::time::timeout(WRITE_TIMEOUT, stream.write_all(&encode(&m))).await {
                        Ok(Ok(())) => {}
                        Ok(Err(e)) => {
                            let _ = events.send(ConnEvent::Disconnected { conn, reason: format!("write failed: {e}") }.into());
                            return;
                        }
                        Err(_) => {
                            let _ = events.send(ConnEvent::Disconnected { conn, reason: format!("write timed out after {WRITE_TIMEOUT:?}") }.into());
                            return;
                        }
                    }
                }
                Some(Outgoing::Close) | None => {
                    let _ = tokio::time::timeout(WRITE_TIMEOUT, stream.shutdown()).await;
                    let _ = events.send(ConnEvent::Disconnected { conn, reason: "closed by the coordinator".into() }.into());
                    return;
                }
            },
            _ = tokio::time::sleep_until(join_deadline), if !joined(&tx) => {
                log.warn("no-join", || format!("dropping rendezvous peer {peer}: no Join within {JOIN_FRAME_TIMEOUT:?}"));
                return;
            }
        }
    }
}

/// The kind of a bad first frame, for [`RateLimitedLog`].
fn protocol_error_kind(e: &ProtocolError) -> &'static str {
    match e {
        ProtocolError::TooLarge(_) => "frame-too-large",
        ProtocolError::Malformed(_) | ProtocolError::Truncated { .. } => "frame-malformed",
        ProtocolError::Closed | ProtocolError::Io(_) => "frame-io",
    }
}

/// A message's type, for logs (never its token).
fn kind(m: &WorkerMsg) -> &'static str {
    match m {
        WorkerMsg::Join { .. } => "Join",
        WorkerMsg::Bootstrap { .. } => "Bootstrap",
        WorkerMsg::Heartbeat { .. } => "Heartbeat",
        WorkerMsg::Metrics { .. } => "Metrics",
        WorkerMsg::Done { .. } => "Done",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_are_taken_whole_and_limited() {
        let hb = WorkerMsg::Heartbeat { rank: 1, step: 2 };
        let mut buf = encode(&hb);
        buf.extend_from_slice(&encode(&hb)[..3]);
        assert_eq!(take_frame(&mut buf).unwrap(), Some(hb.clone()));
        assert_eq!(take_frame(&mut buf).unwrap(), None);
        assert_eq!(buf.len(), 3);
        let mut big = ((MAX_MESSAGE_BYTES + 1) as u32).to_be_bytes().to_vec();
        assert!(matches!(take_frame(&mut big), Err(ProtocolError::TooLarge(_))));
        let mut garbage = 3u32.to_be_bytes().to_vec();
        garbage.extend_from_slice(b"{x]");
        assert!(matches!(take_frame(&mut garbage), Err(ProtocolError::Malformed(_))));
    }
}
