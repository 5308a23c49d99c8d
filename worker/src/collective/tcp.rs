//! CPU collectives between processes over TCP: a star through rank 0 for
//! bootstrap and small control messages, a full mesh for tensors.
//!
//! Rank 0 binds a listener (its `host:port` is the bootstrap that the
//! coordinator hands to the other ranks); ranks 1.. connect and introduce
//! themselves with the job token. Then every rank binds a listener of its
//! own on the address it reaches the root from, the addresses are
//! exchanged over the star, and each pair of ranks connects once (the
//! higher rank dials, presenting the token) — see [`super::tcp_mesh`].
//!
//! Tensor collectives run over the mesh, without a root: an all-reduce is a
//! reduce-scatter (rank r receives slice r of every rank's buffer and sums
//! the slices in rank order — the same arithmetic as the thread backend, so
//! both are bit-identical) followed by an all-gather of the summed slices.
//! Each rank sends and receives 2·(W−1)/W of the buffer, the bandwidth of a
//! ring all-reduce, and no process carries more than its share.
//! `all_gather_bytes` (cursors, flags) stays on the star. Frames carry the
//! operation and its sequence number, so a rank that calls collectives in a
//! different order is reported as desynchronised instead of producing
//! garbage. Socket reads and writes time out.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};

use candle_core::Tensor;

use super::tcp_mesh::balanced;
use super::{host_f32, to_tensor, CResult, Collective, CollectiveError, ReduceDtype};
use crate::protocol::tokens_match;

const MAGIC: u32 = 0x4E46_4331; // "NFC1"
/// Largest accepted payload: 4 GiB of f32 would be a 1B-parameter model;
/// anything above this on a CPU backend is a corrupt header.
const MAX_PAYLOAD: u64 = 1 << 32;
const MAX_TOKEN: usize = 256;

fn op_code(op: &str) -> u8 {
    match op {
        "all_reduce" => 1,
        "reduce_scatter" => 2,
        "all_gather" => 3,
        "all_gather_bytes" => 4,
        _ => 0,
    }
}

/// The root's listener, bound before the job starts.
#[derive(Debug)]
pub struct TcpRoot {
    listener: TcpListener,
}

impl TcpRoot {
    /// Binds `bind` (e.g. `127.0.0.1:0`).
    pub fn bind(bind: &str) -> std::io::Result<Self> {
        Ok(Self { listener: TcpListener::bind(bind)? })
    }

    pub fn local_addr(&self) -> std::io::Result<SocketAddr> {
        self.listener.local_addr()
    }
}

#[derive(Debug)]
enum Role {
    /// `peers[r - 1]` is the connection to rank r.
    Root {
        peers: Vec<TcpStream>,
    },
    Leaf {
        root: TcpStream,
    },
}

#[derive(Debug)]
pub struct TcpCollective {
    pub(super) rank: usize,
    pub(super) world: usize,
    pub(super) timeout: Duration,
    pub(super) seq: u64,
    role: Role,
    /// `mesh[r]`: the direct connection to rank r (None for this rank).
    pub(super) mesh: Vec<Option<TcpStream>>,
    /// What reductions carry on the wire.
    pub(super) reduce: ReduceDtype,
}

pub(super) fn io_err(
    rank: usize,
    peer: usize,
    op: &'static str,
    seq: u64,
    timeout: Duration,
    e: std::io::Error,
) -> CollectiveError {
    match e.kind() {
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut => {
            CollectiveError::Timeout { rank, op, seq, waited: timeout, waiting_for: format!("rank {peer}") }
        }
        _ => CollectiveError::Io { rank, peer, source: e },
    }
}

pub(super) fn configure(s: &TcpStream, timeout: Duration) -> std::io::Result<()> {
    s.set_nodelay(true)?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))
}

impl TcpCollective {
    /// Rank 0: accepts `world − 1` peers that present `token`.
    pub fn accept(root: TcpRoot, world: usize, token: &str, timeout: Duration) -> CResult<Self> {
        let deadline = Instant::now() + timeout;
        root.listener.set_nonblocking(true).map_err(|e| CollectiveError::Bootstrap(e.to_string()))?;
        let mut peers: Vec<Option<TcpStream>> = (1..world).map(|_| None).collect();
        let mut have = 0;
        while have < world - 1 {
            match root.listener.accept() {
                Ok((s, addr)) => {
                    s.set_nonblocking(false).map_err(|e| CollectiveError::Bootstrap(e.to_string()))?;
                    configure(&s, timeout).map_err(|e| CollectiveError::Bootstrap(e.to_string()))?;
                    match read_hello(&s, world, token) {
                        Ok(r) if r >= 1 && r < world && peers[r - 1].is_none() => {
                            peers[r - 1] = Some(s);
                            have += 1;
                        }
                        Ok(r) => tracing::warn!(peer = %addr, "collective: refused duplicate or out-of-range rank {r}"),
                        Err(e) => tracing::warn!(peer = %addr, "collective: refused connection: {e}"),
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if Instant::now() >= deadline {
                        let missing: Vec<usize> = (1..world).filter(|r| peers[r - 1].is_none()).collect();
                        return Err(CollectiveError::Timeout {
                            rank: 0,
                            op: "bootstrap",
                            seq: 0,
                            waited: timeout,
                            waiting_for: format!("ranks {missing:?} to connect"),
                        });
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(e) => return Err(CollectiveError::Bootstrap(e.to_string())),
            }
        }
        let peers: Vec<TcpStream> = peers.into_iter().map(Option::unwrap).collect();
        let ip = match peers.first() {
            Some(p) => p.local_addr().map_err(|e| CollectiveError::Bootstrap(e.to_string()))?.ip(),
            None => root.listener.local_addr().map_err(|e| CollectiveError::Bootstrap(e.to_string()))?.ip(),
        };
        let mut c = Self {
            rank: 0,
            world,
            timeout,
            seq: 0,
            role: Role::Root { peers },
            mesh: Vec::new(),
            reduce: ReduceDtype::F32,
        };
        c.build_mesh(ip, token, deadline)?;
        Ok(c)
    }

    /// Rank r ≥ 1: connects to the root at `addr` (retrying until the deadline).
    pub fn connect(addr: &str, rank: usize, world: usize, token: &str, timeout: Duration) -> CResult<Self> {
        let deadline = Instant::now() + timeout;
        let s = loop {
            match TcpStream::connect(addr) {
                Ok(s) => break s,
                Err(e) if Instant::now() < deadline => {
                    tracing::debug!("collective: connecting to {addr}: {e}; retrying");
                    std::thread::sleep(Duration::from_millis(20));
                }
                Err(e) => {
                    return Err(CollectiveError::Bootstrap(format!("rank {rank}: connecting to root {addr}: {e}")))
                }
            }
        };
        configure(&s, timeout).map_err(|e| CollectiveError::Bootstrap(e.to_string()))?;
        (&s).write_all(&hello(rank, world, token)).map_err(|e| CollectiveError::Io { rank, peer: 0, source: e })?;
        let ip = s.local_addr().map_err(|e| CollectiveError::Bootstrap(e.to_string()))?.ip();
        let mut c = Self {
            rank,
            world,
            timeout,
            seq: 0,
            role: Role::Leaf { root: s },
            mesh: Vec::new(),
            reduce: ReduceDtype::F32,
        };
        c.build_mesh(ip, token, deadline)?;
        Ok(c)
    }

    pub(super) fn send(&self, mut s: &TcpStream, peer: usize, op: &'static str, payload: &[u8]) -> CResult<()> {
        let mut h = Vec::with_capacity(21);
        h.extend_from_slice(&MAGIC.to_le_bytes());
        h.push(op_code(op));
        h.extend_from_slice(&self.seq.to_le_bytes());
        h.extend_from_slice(&(payload.len() as u64).to_le_bytes());
        s.write_all(&h)
            .and_then(|_| s.write_all(payload))
            .map_err(|e| io_err(self.rank, peer, op, self.seq, self.timeout, e))
    }

    pub(super) fn recv(&self, mut s: &TcpStream, peer: usize, op: &'static str) -> CResult<Vec<u8>> {
        let mut h = [0u8; 21];
        s.read_exact(&mut h).map_err(|e| io_err(self.rank, peer, op, self.seq, self.timeout, e))?;
        let magic = u32::from_le_bytes(h[0..4].try_into().unwrap());
        let code = h[4];
        let seq = u64::from_le_bytes(h[5..13].try_into().unwrap());
        let len = u64::from_le_bytes(h[13..21].try_into().unwrap());
        if magic != MAGIC || code != op_code(op) || seq != self.seq || len > MAX_PAYLOAD {
            return Err(CollectiveError::Desync {
                rank: self.rank,
                peer,
                expected: format!("{op} #{} (code {})", self.seq, op_code(op)),
                got: format!("code {code} #{seq}, {len} bytes, magic {magic:#x}"),
            });
        }
        let mut buf = vec![0u8; len as usize];
        s.read_exact(&mut buf).map_err(|e| io_err(self.rank, peer, op, self.seq, self.timeout, e))?;
        Ok(buf)
    }

    /// Generic star exchange: every rank's payload reaches the root, which
    /// answers each rank with `answer(rank, all payloads)`.
    pub(super) fn exchange(
        &mut self,
        op: &'static str,
        mine: Vec<u8>,
        answer: impl Fn(usize, &[Vec<u8>]) -> Vec<u8>,
    ) -> CResult<Vec<u8>> {
        self.seq += 1;
        match &self.role {
            Role::Leaf { root } => {
                self.send(root, 0, op, &mine)?;
                self.recv(root, 0, op)
            }
            Role::Root { peers } => {
                let mut all = vec![mine];
                for (i, p) in peers.iter().enumerate() {
                    all.push(self.recv(p, i + 1, op)?);
                }
                for (i, p) in peers.iter().enumerate() {
                    self.send(p, i + 1, op, &answer(i + 1, &all))?;
                }
                Ok(answer(0, &all))
            }
        }
    }
}

/// The introduction a connecting rank sends: magic, rank, world, token.
pub(super) fn hello(rank: usize, world: usize, token: &str) -> Vec<u8> {
    let mut h = Vec::new();
    h.extend_from_slice(&MAGIC.to_le_bytes());
    h.extend_from_slice(&(rank as u32).to_le_bytes());
    h.extend_from_slice(&(world as u32).to_le_bytes());
    h.extend_from_slice(&(token.len() as u16).to_le_bytes());
    h.extend_from_slice(token.as_bytes());
    h
}

pub(super) fn read_hello(mut s: &TcpStream, world: usize, token: &str) -> Result<usize, String> {
    let mut h = [0u8; 14];
    s.read_exact(&mut h).map_err(|e| format!("reading hello: {e}"))?;
    let magic = u32::from_le_bytes(h[0..4].try_into().unwrap());
    let rank = u32::from_le_bytes(h[4..8].try_into().unwrap()) as usize;
    let w = u32::from_le_bytes(h[8..12].try_into().unwrap()) as usize;
    let tlen = u16::from_le_bytes(h[12..14].try_into().unwrap()) as usize;
    if magic != MAGIC {
        return Err(format!("bad magic {magic:#x}"));
    }
    if tlen > MAX_TOKEN {
        return Err(format!("token of {tlen} bytes"));
    }
    let mut t = vec![0u8; tlen];
    s.read_exact(&mut t).map_err(|e| format!("reading token: {e}"))?;
    if !tokens_match(&String::from_utf8_lossy(&t), token) {
        return Err("wrong job token".into());
    }
    if w != world {
        return Err(format!("peer expects world size {w}, this job has {world}"));
    }
    Ok(rank)
}

pub(super) fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

pub(super) fn bytes_f32(b: &[u8]) -> Vec<f32> {
    b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

impl Collective for TcpCollective {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.world
    }
    fn backend(&self) -> &'static str {
        "tcp"
    }
    fn overlappable(&mut self) -> Option<&mut (dyn Collective + Send)> {
        Some(self)
    }

    fn set_reduce_dtype(&mut self, dtype: ReduceDtype) -> CResult<()> {
        self.reduce = dtype;
        Ok(())
    }

    fn all_reduce_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        let v = host_f32(x)?;
        let (n, w) = (v.len(), self.world);
        let mine = self.mesh_reduce_scatter("all_reduce", &v, |r| balanced(n, w, r))?;
        let wire = self.reduce;
        to_tensor(self.mesh_all_gather("all_reduce", &mine, Some(n), wire)?, x.device())
    }

    fn reduce_scatter_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        let (n, w) = (x.elem_count(), self.world);
        if n % w != 0 {
            return Err(CollectiveError::Indivisible { rank: self.rank, op: "reduce_scatter", len: n, world: w });
        }
        let k = n / w;
        let mine = self.mesh_reduce_scatter("reduce_scatter", &host_f32(x)?, |r| r * k..(r + 1) * k)?;
        to_tensor(mine, x.device())
    }

    fn all_gather(&mut self, x: &Tensor) -> CResult<Tensor> {
        to_tensor(self.mesh_all_gather("all_gather", &host_f32(x)?, None, ReduceDtype::F32)?, x.device())
    }

    fn all_gather_bytes(&mut self, bytes: &[u8]) -> CResult<Vec<Vec<u8>>> {
        let out = self.exchange("all_gather_bytes", bytes.to_vec(), |_, all| {
            let mut enc = Vec::new();
            for b in all {
                enc.extend_from_slice(&(b.len() as u64).to_le_bytes());
                enc.extend_from_slice(b);
            }
            enc
        })?;
        let mut res = Vec::with_capacity(self.world);
        let mut i = 0;
        while i + 8 <= out.len() {
            let len = u64::from_le_bytes(out[i..i + 8].try_into().unwrap()) as usize;
            i += 8;
            if i + len > out.len() {
                break;
            }
            res.push(out[i..i + len].to_vec());
            i += len;
        }
        if res.len() != self.world {
            return Err(CollectiveError::Desync {
                rank: self.rank,
                peer: 0,
                expected: format!("{} byte strings", self.world),
                got: format!("{} (malformed answer)", res.len()),
            });
        }
        Ok(res)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collective::tcp_mesh::tests::group;
    use candle_core::Device;

    #[test]
    fn tcp_matches_the_thread_backend_bit_for_bit() {
        let world = 3;
        let data = |r: usize| -> Vec<f32> { (0..12).map(|i| ((i * 7 + r * 13) as f32).sin() * 1e3).collect() };
        let tcp: Vec<Vec<Vec<f32>>> = group(world, Duration::from_secs(10))
            .into_iter()
            .map(|mut c| {
                std::thread::spawn(move || {
                    let x = Tensor::new(data(c.rank()), &Device::Cpu).unwrap();
                    let ar = c.all_reduce_sum(&x).unwrap().to_vec1::<f32>().unwrap();
                    let rs = c.reduce_scatter_sum(&x).unwrap();
                    let ag = c.all_gather(&rs).unwrap().to_vec1::<f32>().unwrap();
                    let b = c.all_gather_bytes(&[c.rank() as u8]).unwrap();
                    assert_eq!(b, vec![vec![0], vec![1], vec![2]]);
                    vec![ar, ag]
                })
            })
            .collect::<Vec<_>>()
            .into_iter()
            .map(|h| h.join().unwrap())
            .collect();
        let g = super::super::threads::ThreadGroup::new(world, Duration::from_secs(10));
        let thr: Vec<Vec<f32>> = (0..world)
            .map(|r| {
                let mut c = g.member(r);
                std::thread::spawn(move || {
                    c.all_reduce_sum(&Tensor::new(data(r), &Device::Cpu).unwrap()).unwrap().to_vec1::<f32>().unwrap()
                })
            })
            .collect::<Vec<_>>()
            .into_iter()
            .map(|h| h.join().unwrap())
            .collect();
        for r in 0..world {
            assert_eq!(tcp[r][0], thr[r], "all_reduce bits differ on rank {r}");
            assert_eq!(tcp[r][1], thr[r], "reduce_scatter+all_gather differs on rank {r}");
        }
    }

    #[test]
    fn wrong_token_is_refused_and_the_root_times_out_naming_the_rank() {
        let root = TcpRoot::bind("127.0.0.1:0").unwrap();
        let addr = root.local_addr().unwrap().to_string();
        let h = std::thread::spawn(move || {
            let _ = TcpCollective::connect(&addr, 1, 2, "wrong", Duration::from_secs(2));
            std::thread::sleep(Duration::from_millis(600));
        });
        let e = TcpCollective::accept(root, 2, "tok", Duration::from_millis(400)).unwrap_err().to_string();
        h.join().unwrap();
        assert!(e.contains("[1]") && e.contains("timed out"), "{e}");
    }

    #[test]
    fn a_dead_peer_is_an_error_not_a_hang() {
        let mut g = group(2, Duration::from_millis(500));
        let leaf = g.pop().unwrap();
        drop(leaf);
        let mut root = g.pop().unwrap();
        let t0 = Instant::now();
        let e = root.barrier().unwrap_err().to_string();
        assert!(t0.elapsed() < Duration::from_secs(3), "{e}");
        assert!(e.contains("rank 1"), "{e}");
    }
}
