//! The rendezvous / supervision wire protocol between workers and the
//! coordinator.
//!
//! Framing: a 4-byte big-endian payload length, then a UTF-8 JSON object
//! `{"type": "...", ...}` (serde-tagged, unknown fields refused). Frames
//! larger than [`MAX_MESSAGE_BYTES`] are refused before any allocation, so a
//! malformed or hostile peer cannot make either side allocate or panic; it is
//! dropped and logged. Every `Join` carries [`PROTOCOL_VERSION`] and the
//! job token; the coordinator compares tokens in constant time.
//!
//! Sequence (one *generation* of the job; a restart starts a new one):
//! ```text
//! worker → Join{version, token, host, pid, local_rank, rank?, world?}
//! coord  → Assign{rank, world, generation, job_id}          (once all joined)
//! rank 0 → Bootstrap{data}   (TCP collective address or NCCL unique id, hex)
//! coord  → Start{bootstrap}                                  (to every rank)
//! worker → Metrics{rank, addr}    the address its `/metrics` bound (metrics on),
//!                                   for the coordinator's Prometheus targets file
//! worker → Heartbeat{rank, step}   every heartbeat interval
//! coord  → Ack{step}               answers each heartbeat (a worker that hears
//!                                   nothing for a while has lost its coordinator)
//! worker → Done{rank, exit_code, message}
//! coord  → Stop{reason}            (a peer failed, the job is restarting or cancelled)
//! coord  → Refused{reason}         (bad token, version, duplicate rank...) then close
//! ```

use std::io::{Read, Write};

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Version of this protocol; a `Join` with another version is refused.
pub const PROTOCOL_VERSION: u32 = 2;

/// Largest accepted frame payload. The biggest legitimate message is a
/// `Bootstrap`/`Start` with an NCCL unique id (128 bytes → 256 hex chars),
/// so 64 KiB leaves room for error messages without letting a peer make us
/// buffer much.
pub const MAX_MESSAGE_BYTES: usize = 64 * 1024;

/// Messages a worker sends.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum WorkerMsg {
    Join {
        version: u32,
        token: String,
        host: String,
        pid: u32,
        local_rank: usize,
        /// Rank requested by the launcher's environment (RANK, SLURM_PROCID...); None = assign.
        rank: Option<usize>,
        /// World size the worker's environment expects, if it knows one.
        world: Option<usize>,
    },
    Bootstrap {
        /// Hex-encoded bootstrap bytes: a `host:port` for the TCP collective, a NCCL unique id.
        data: String,
    },
    Heartbeat {
        rank: usize,
        step: u64,
    },
    /// The address this rank's `/metrics` endpoint bound (its port also
    /// when the kernel picked it: `metrics.port = "any"`); sent once, after
    /// `Start`.
    Metrics {
        rank: usize,
        addr: std::net::SocketAddr,
    },
    Done {
        rank: usize,
        exit_code: i32,
        message: String,
    },
}

/// Messages the coordinator sends.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum CoordMsg {
    Assign {
        rank: usize,
        world: usize,
        generation: u64,
        job_id: String,
    },
    Start {
        bootstrap: String,
    },
    /// Answer to a `Heartbeat`, so a worker notices a coordinator that is
    /// alive to TCP but frozen (SIGSTOP, a hung host) and stops on its own.
    Ack {
        step: u64,
    },
    Stop {
        reason: String,
    },
    Refused {
        reason: String,
    },
}

#[derive(Debug, Error)]
pub enum ProtocolError {
    #[error("frame of {0} bytes exceeds the {MAX_MESSAGE_BYTES}-byte limit")]
    TooLarge(usize),
    #[error("truncated frame: expected {expected} bytes, got {got}")]
    Truncated { expected: usize, got: usize },
    #[error("malformed message: {0}")]
    Malformed(String),
    #[error("connection closed")]
    Closed,
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
}

/// Encodes one message as a frame.
pub fn encode<T: Serialize>(msg: &T) -> Vec<u8> {
    let payload = serde_json::to_vec(msg).expect("protocol messages always serialise");
    let mut out = Vec::with_capacity(4 + payload.len());
    out.extend_from_slice(&(payload.len() as u32).to_be_bytes());
    out.extend_from_slice(&payload);
    out
}

/// Decodes one complete frame (header + payload) from `bytes`.
pub fn decode<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, ProtocolError> {
    if bytes.len() < 4 {
        return Err(ProtocolError::Truncated { expected: 4, got: bytes.len() });
    }
    let len = u32::from_be_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]) as usize;
    if len > MAX_MESSAGE_BYTES {
        return Err(ProtocolError::TooLarge(len));
    }
    let payload = &bytes[4..];
    if payload.len() < len {
        return Err(ProtocolError::Truncated { expected: len, got: payload.len() });
    }
    if payload.len() > len {
        return Err(ProtocolError::Malformed(format!("{} trailing bytes after the frame", payload.len() - len)));
    }
    decode_payload(payload)
}

/// Decodes a frame payload (the JSON object).
pub fn decode_payload<T: for<'de> Deserialize<'de>>(payload: &[u8]) -> Result<T, ProtocolError> {
    serde_json::from_slice(payload).map_err(|e| ProtocolError::Malformed(e.to_string()))
}

/// Writes one message to a blocking stream.
pub fn write_message<W: Write, T: Serialize>(w: &mut W, msg: &T) -> Result<(), ProtocolError> {
    w.write_all(&encode(msg))?;
    w.flush()?;
    Ok(())
}

/// Reads one message from a blocking stream; the length is checked before
/// the payload is buffered.
pub fn read_message<R: Read, T: for<'de> Deserialize<'de>>(r: &mut R) -> Result<T, ProtocolError> {
    let mut header = [0u8; 4];
    match r.read_exact(&mut header) {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::UnexpectedEof => return Err(ProtocolError::Closed),
        Err(e) => return Err(e.into()),
    }
    let len = u32::from_be_bytes(header) as usize;
    if len > MAX_MESSAGE_BYTES {
        return Err(ProtocolError::TooLarge(len));
    }
    let mut payload = vec![0u8; len];
    r.read_exact(&mut payload).map_err(|e| match e.kind() {
        std::io::ErrorKind::UnexpectedEof => ProtocolError::Truncated { expected: len, got: 0 },
        _ => ProtocolError::Io(e),
    })?;
    decode_payload(&payload)
}

/// Constant-time comparison of two tokens (no early exit on the first
/// differing byte; the length difference is folded in).
pub fn tokens_match(a: &str, b: &str) -> bool {
    let (a, b) = (a.as_bytes(), b.as_bytes());
    let mut diff = (a.len() ^ b.len()) as u64;
    for i in 0..a.len().max(b.len()) {
        let x = *a.get(i).unwrap_or(&0);
        let y = *b.get(i).unwrap_or(&0);
        diff |= (x ^ y) as u64;
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use nf_model::Rng;

    fn samples() -> Vec<WorkerMsg> {
        vec![
            WorkerMsg::Join {
                version: PROTOCOL_VERSION,
                token: "t0k".into(),
                host: "node01".into(),
                pid: 42,
                local_rank: 1,
                rank: Some(3),
                world: Some(8),
            },
            WorkerMsg::Bootstrap { data: "00ff".into() },
            WorkerMsg::Heartbeat { rank: 2, step: 17 },
            WorkerMsg::Metrics { rank: 3, addr: "10.0.0.3:40123".parse().unwrap() },
            WorkerMsg::Done { rank: 0, exit_code: 0, message: "ok".into() },
        ]
    }

    #[test]
    fn round_trip() {
        for m in samples() {
            assert_eq!(decode::<WorkerMsg>(&encode(&m)).unwrap(), m);
            let mut buf = vec![];
            write_message(&mut buf, &m).unwrap();
            assert_eq!(read_message::<_, WorkerMsg>(&mut buf.as_slice()).unwrap(), m);
        }
        let c = CoordMsg::Assign { rank: 1, world: 2, generation: 0, job_id: "j".into() };
        assert_eq!(decode::<CoordMsg>(&encode(&c)).unwrap(), c);
    }

    #[test]
    fn oversized_frames_are_refused_before_allocation() {
        let mut frame = ((MAX_MESSAGE_BYTES + 1) as u32).to_be_bytes().to_vec();
        frame.extend_from_slice(b"{}");
        assert!(matches!(decode::<WorkerMsg>(&frame), Err(ProtocolError::TooLarge(_))));
        assert!(matches!(read_message::<_, WorkerMsg>(&mut frame.as_slice()), Err(ProtocolError::TooLarge(_))));
        let huge = u32::MAX.to_be_bytes();
        assert!(matches!(read_message::<_, WorkerMsg>(&mut huge.as_slice()), Err(ProtocolError::TooLarge(_))));
    }

    #[test]
    fn unknown_fields_and_types_are_malformed() {
        let bad = [
            br#"{"type":"join","version":1}"#.to_vec(),
            br#"{"type":"heartbeat","rank":1,"step":2,"extra":3}"#.to_vec(),
            br#"{"type":"reboot"}"#.to_vec(),
            br#"[1,2,3]"#.to_vec(),
            br#"{"type":"heartbeat","rank":-1,"step":2}"#.to_vec(),
        ];
        for p in bad {
            let mut frame = (p.len() as u32).to_be_bytes().to_vec();
            frame.extend_from_slice(&p);
            assert!(
                matches!(decode::<WorkerMsg>(&frame), Err(ProtocolError::Malformed(_))),
                "{}",
                String::from_utf8_lossy(&p)
            );
        }
    }

    #[test]
    fn random_and_truncated_bytes_never_panic() {
        let mut rng = Rng::new(99);
        let valid: Vec<Vec<u8>> = samples().iter().map(encode).collect();
        for i in 0..20_000 {
            let bytes: Vec<u8> = if i % 2 == 0 {
                // random garbage with a plausible header
                let n = rng.below(64) as usize;
                let mut b: Vec<u8> = (0..n).map(|_| rng.below(256) as u8).collect();
                if n >= 4 && i % 4 == 0 {
                    b[..4].copy_from_slice(&((n - 4) as u32).to_be_bytes());
                }
                b
            } else {
                // a valid frame, truncated or with one byte flipped
                let v = &valid[rng.below(valid.len() as u64) as usize];
                let mut b = v[..rng.below(v.len() as u64 + 1) as usize].to_vec();
                if !b.is_empty() && rng.below(2) == 0 {
                    let j = rng.below(b.len() as u64) as usize;
                    b[j] ^= 1 << rng.below(8);
                }
                b
            };
            let _ = decode::<WorkerMsg>(&bytes);
            let _ = decode::<CoordMsg>(&bytes);
            let _ = read_message::<_, WorkerMsg>(&mut bytes.as_slice());
        }
    }

    #[test]
    fn token_comparison() {
        assert!(tokens_match("abc", "abc"));
        assert!(!tokens_match("abc", "abd"));
        assert!(!tokens_match("abc", "abcd"));
        assert!(!tokens_match("", "a"));
        assert!(tokens_match("", ""));
    }
}
