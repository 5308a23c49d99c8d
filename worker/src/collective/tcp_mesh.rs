//! The TCP backend's data plane: a full mesh of rank-to-rank connections
//! and the root-less reduce-scatter and all-gather built on it.
//!
//! Why a mesh rather than a ring: a ring all-reduce adds each slice in a
//! rotated rank order, so its sums would differ in the last bits from the
//! thread backend's and from world size 1's. Here the owner of slice r adds
//! every rank's copy in rank order 0..W−1 — the thread backend's arithmetic —
//! while each rank still sends and receives only 2·(W−1)/W of the buffer,
//! what a ring moves. The price is W−1 sockets per rank (63 at 64 ranks).
//!
//! Every exchange sends to all peers from one thread per peer while this
//! thread receives from the peers in rank order, so two ranks sending large
//! buffers to each other never wait on each other's full socket buffers.

use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::ops::Range;
use std::time::{Duration, Instant};

use super::tcp::{bytes_f32, configure, f32_bytes, hello, read_hello, TcpCollective};
use super::{round_bf16, sum_in_rank_order, CResult, Collective, CollectiveError, ReduceDtype};

/// `v` as the wire carries it: f32, or bf16 (rounded to nearest even).
fn encode(v: &[f32], wire: ReduceDtype) -> Vec<u8> {
    match wire {
        ReduceDtype::F32 => f32_bytes(v),
        ReduceDtype::Bf16 => v.iter().flat_map(|x| half::bf16::from_f32(*x).to_le_bytes()).collect(),
    }
}

fn decode(b: &[u8], wire: ReduceDtype) -> Vec<f32> {
    match wire {
        ReduceDtype::F32 => bytes_f32(b),
        ReduceDtype::Bf16 => b.chunks_exact(2).map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32()).collect(),
    }
}

/// Slice `r` of `n` elements split as evenly as possible over `w` ranks.
pub fn balanced(n: usize, w: usize, r: usize) -> Range<usize> {
    (r * n / w)..((r + 1) * n / w)
}

fn boot(rank: usize, what: impl std::fmt::Display) -> CollectiveError {
    CollectiveError::Bootstrap(format!("rank {rank}: mesh: {what}"))
}

impl TcpCollective {
    /// Connects every pair of ranks once: each rank listens on `ip` (the
    /// address it reaches the root from), the addresses go round the star,
    /// rank i dials every rank below it and accepts every rank above it.
    pub(super) fn build_mesh(&mut self, ip: IpAddr, token: &str, deadline: Instant) -> CResult<()> {
        let (rank, world) = (self.rank, self.world);
        self.mesh = (0..world).map(|_| None).collect();
        if world == 1 {
            return Ok(());
        }
        let listener =
            TcpListener::bind(SocketAddr::new(ip, 0)).map_err(|e| boot(rank, format!("binding {ip}: {e}")))?;
        let me = listener.local_addr().map_err(|e| boot(rank, e))?.to_string();
        let table = self.all_gather_bytes(me.as_bytes())?;
        let addrs: Vec<String> = table.iter().map(|b| String::from_utf8_lossy(b).into_owned()).collect();
        for (peer, addr) in addrs.iter().enumerate().take(rank) {
            let s = loop {
                match TcpStream::connect(addr) {
                    Ok(s) => break s,
                    Err(e) if Instant::now() < deadline => {
                        tracing::debug!(
                            "collective mesh: rank {rank} connecting to rank {peer} at {addr}: {e}; retrying"
                        );
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    Err(e) => return Err(boot(rank, format!("connecting to rank {peer} at {addr}: {e}"))),
                }
            };
            configure(&s, self.timeout).map_err(|e| boot(rank, e))?;
            std::io::Write::write_all(&mut &s, &hello(rank, world, token)).map_err(|e| CollectiveError::Io {
                rank,
                peer,
                source: e,
            })?;
            self.mesh[peer] = Some(s);
        }
        listener.set_nonblocking(true).map_err(|e| boot(rank, e))?;
        let mut missing = world - 1 - rank;
        while missing > 0 {
            match listener.accept() {
                Ok((s, from)) => {
                    s.set_nonblocking(false).map_err(|e| boot(rank, e))?;
                    configure(&s, self.timeout).map_err(|e| boot(rank, e))?;
                    match read_hello(&s, world, token) {
                        Ok(p) if p > rank && p < world && self.mesh[p].is_none() => {
                            self.mesh[p] = Some(s);
                            missing -= 1;
                        }
                        Ok(p) => {
                            tracing::warn!(peer = %from, "collective mesh: rank {rank} refused duplicate or unexpected rank {p}")
                        }
                        Err(e) => {
                            tracing::warn!(peer = %from, "collective mesh: rank {rank} refused a connection: {e}")
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                    if Instant::now() >= deadline {
                        let waiting: Vec<usize> = (rank + 1..world).filter(|&p| self.mesh[p].is_none()).collect();
                        return Err(CollectiveError::Timeout {
                            rank,
                            op: "bootstrap",
                            seq: 0,
                            waited: self.timeout,
                            waiting_for: format!("ranks {waiting:?} to connect to the mesh"),
                        });
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
                Err(e) => return Err(boot(rank, e)),
            }
        }
        Ok(())
    }

    /// Sends `payload(p)` to every peer p and receives one frame from each;
    /// the result is indexed by rank (this rank's slot empty).
    fn mesh_exchange<'a>(&self, op: &'static str, payload: impl Fn(usize) -> &'a [u8] + Sync) -> CResult<Vec<Vec<u8>>> {
        let (rank, world) = (self.rank, self.world);
        std::thread::scope(|sc| {
            let senders: Vec<_> = (0..world)
                .filter(|&p| p != rank)
                .map(|p| {
                    let (s, bytes) = (self.mesh[p].as_ref().expect("mesh connected"), payload(p));
                    sc.spawn(move || self.send(s, p, op, bytes))
                })
                .collect();
            let mut got = vec![Vec::new(); world];
            let mut first_err = None;
            for (p, slot) in got.iter_mut().enumerate() {
                if p == rank || first_err.is_some() {
                    continue;
                }
                match self.recv(self.mesh[p].as_ref().expect("mesh connected"), p, op) {
                    Ok(b) => *slot = b,
                    Err(e) => first_err = Some(e),
                }
            }
            for h in senders {
                if let Err(e) = h.join().expect("a mesh sender panicked") {
                    first_err.get_or_insert(e);
                }
            }
            match first_err {
                Some(e) => Err(e),
                None => Ok(got),
            }
        })
    }

    /// Rank r's slice `slice(r)` of the sum of every rank's `v`, added in
    /// rank order.
    pub(super) fn mesh_reduce_scatter(
        &mut self,
        op: &'static str,
        v: &[f32],
        slice: impl Fn(usize) -> Range<usize>,
    ) -> CResult<Vec<f32>> {
        self.seq += 1;
        let (rank, world, wire) = (self.rank, self.world, self.reduce);
        let parts: Vec<Vec<u8>> =
            (0..world).map(|p| if p == rank { Vec::new() } else { encode(&v[slice(p)], wire) }).collect();
        let got = self.mesh_exchange(op, |p| parts[p].as_slice())?;
        let mine = slice(rank);
        // this rank's own slice counts as if it had travelled too
        let own = decode(&encode(&v[mine.clone()], wire), wire);
        let bufs: Vec<Vec<f32>> = got.iter().map(|b| decode(b, wire)).collect();
        let refs: Vec<&[f32]> =
            (0..world).map(|p| if p == rank { own.as_slice() } else { bufs[p].as_slice() }).collect();
        if let Some(p) = (0..world).find(|&p| refs[p].len() != mine.len()) {
            return Err(CollectiveError::Desync {
                rank,
                peer: p,
                expected: format!("{op} #{}: slice of {} elements", self.seq, mine.len()),
                got: format!("{} elements (ranks called it with different sizes)", refs[p].len()),
            });
        }
        let mut sum = sum_in_rank_order(&refs, 0..mine.len());
        if wire == ReduceDtype::Bf16 {
            round_bf16(&mut sum); // as it travels back: the same bits on every rank
        }
        Ok(sum)
    }

    /// Every rank's `v`, concatenated in rank order, carried as `wire`
    /// (bf16 only for values already rounded to it); `total` checks the length.
    pub(super) fn mesh_all_gather(
        &mut self,
        op: &'static str,
        v: &[f32],
        total: Option<usize>,
        wire: ReduceDtype,
    ) -> CResult<Vec<f32>> {
        self.seq += 1;
        let bytes = encode(v, wire);
        let got = self.mesh_exchange(op, |_| bytes.as_slice())?;
        let mut out = Vec::with_capacity(total.unwrap_or(v.len() * self.world));
        for (p, b) in got.iter().enumerate() {
            if p == self.rank {
                out.extend_from_slice(v);
            } else {
                out.extend(decode(b, wire));
            }
        }
        if let Some(n) = total.filter(|&n| n != out.len()) {
            return Err(CollectiveError::Desync {
                rank: self.rank,
                peer: 0,
                expected: format!("{op} #{} of {n} elements", self.seq),
                got: format!("{} elements (ranks called it with different sizes)", out.len()),
            });
        }
        Ok(out)
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::collective::tcp::TcpRoot;
    use candle_core::{Device, Tensor};

    pub(crate) fn group(world: usize, timeout: Duration) -> Vec<TcpCollective> {
        let root = TcpRoot::bind("127.0.0.1:0").unwrap();
        let addr = root.local_addr().unwrap().to_string();
        let leaves: Vec<_> = (1..world)
            .map(|r| {
                let a = addr.clone();
                std::thread::spawn(move || TcpCollective::connect(&a, r, world, "tok", timeout).unwrap())
            })
            .collect();
        let mut all = vec![TcpCollective::accept(root, world, "tok", timeout).unwrap()];
        all.extend(leaves.into_iter().map(|h| h.join().unwrap()));
        all
    }

    /// Runs `f` on every member of a TCP group of `world`, one thread each.
    fn on_each<T: Send + 'static>(
        world: usize,
        f: impl Fn(&mut TcpCollective) -> T + Send + Sync + Copy + 'static,
    ) -> Vec<T> {
        let hs: Vec<_> = group(world, Duration::from_secs(20))
            .into_iter()
            .map(|mut c| std::thread::spawn(move || f(&mut c)))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    }

    fn data(r: usize, n: usize) -> Vec<f32> {
        (0..n).map(|i| ((i * 7 + r * 13) as f32).sin() * 1e3 + (r as f32) * 1e-3).collect()
    }

    #[test]
    fn balanced_slices_cover_the_buffer() {
        for (n, w) in [(10, 3), (3, 5), (0, 4), (64, 8)] {
            let all: Vec<usize> = (0..w).flat_map(|r| balanced(n, w, r)).collect();
            assert_eq!(all, (0..n).collect::<Vec<_>>(), "n {n} w {w}");
        }
    }

    #[test]
    fn mesh_all_reduce_equals_the_rank_order_sum_at_2_3_5_and_8_ranks() {
        for world in [2, 3, 5, 8] {
            // 1001 elements: slices of unequal length, and fewer than world for none
            let n = 1001;
            let got = on_each(world, move |c| {
                let x = Tensor::new(data(c.rank(), n), &Device::Cpu).unwrap();
                c.all_reduce_sum(&x).unwrap().to_vec1::<f32>().unwrap()
            });
            let bufs: Vec<Vec<f32>> = (0..world).map(|r| data(r, n)).collect();
            let refs: Vec<&[f32]> = bufs.iter().map(|b| b.as_slice()).collect();
            let want = sum_in_rank_order(&refs, 0..n);
            for (r, g) in got.iter().enumerate() {
                assert_eq!(g, &want, "world {world}: rank {r}'s all-reduce differs from the rank-order sum");
            }
        }
    }

    #[test]
    fn bf16_reduction_rounds_each_contribution_and_the_sum_and_matches_the_thread_backend() {
        let (world, n) = (3, 257);
        let tcp = on_each(world, move |c| {
            c.set_reduce_dtype(ReduceDtype::Bf16).unwrap();
            let x = Tensor::new(data(c.rank(), n), &Device::Cpu).unwrap();
            let ar = c.all_reduce_sum(&x).unwrap().to_vec1::<f32>().unwrap();
            let xs = Tensor::new(data(c.rank(), 255), &Device::Cpu).unwrap();
            let rs = c.reduce_scatter_sum(&xs).unwrap().to_vec1::<f32>().unwrap();
            // all_gather stays f32 (it moves parameters)
            let ag = c.all_gather(&Tensor::new(vec![1.0f32 + 1e-6 * c.rank() as f32], &Device::Cpu).unwrap()).unwrap();
            (ar, rs, ag.to_vec1::<f32>().unwrap())
        });
        let rounded: Vec<Vec<f32>> = (0..world)
            .map(|r| {
                let mut v = data(r, n);
                round_bf16(&mut v);
                v
            })
            .collect();
        let refs: Vec<&[f32]> = rounded.iter().map(|b| b.as_slice()).collect();
        let mut want = sum_in_rank_order(&refs, 0..n);
        round_bf16(&mut want);
        let g = crate::collective::threads::ThreadGroup::new(world, Duration::from_secs(10));
        let threads: Vec<(Vec<f32>, Vec<f32>)> = (0..world)
            .map(|r| {
                let mut c = g.member(r);
                std::thread::spawn(move || {
                    c.set_reduce_dtype(ReduceDtype::Bf16).unwrap();
                    let ar = c
                        .all_reduce_sum(&Tensor::new(data(r, n), &Device::Cpu).unwrap())
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap();
                    let rs = c
                        .reduce_scatter_sum(&Tensor::new(data(r, 255), &Device::Cpu).unwrap())
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap();
                    (ar, rs)
                })
            })
            .collect::<Vec<_>>()
            .into_iter()
            .map(|h| h.join().unwrap())
            .collect();
        let exact: Vec<Vec<f32>> = (0..world).map(|r| data(r, n)).collect();
        let exact_refs: Vec<&[f32]> = exact.iter().map(|b| b.as_slice()).collect();
        let f32_sum = sum_in_rank_order(&exact_refs, 0..n);
        for r in 0..world {
            assert_eq!(tcp[r].0, want, "rank {r}: bf16 all-reduce is not round(Σ round(x))");
            assert_eq!(
                (&tcp[r].0, &tcp[r].1),
                (&threads[r].0, &threads[r].1),
                "rank {r}: TCP and threads differ in bf16"
            );
            assert_eq!(tcp[r].2, vec![1.0, 1.0 + 1e-6, 1.0 + 2e-6], "all_gather must stay f32");
            // bf16 keeps 8 bits of mantissa: each value within ~3 ulps of bf16 of the f32 sum's magnitude
            for (a, b) in tcp[r].0.iter().zip(&f32_sum) {
                assert!((a - b).abs() <= 3.0 * 2f32.powi(-8) * (b.abs() + 3e3), "{a} vs {b}");
            }
        }
        assert_ne!(tcp[0].0, f32_sum, "bf16 must actually round");
    }

    #[test]
    fn a_backend_without_bf16_says_so() {
        struct F32Only;
        impl Collective for F32Only {
            fn rank(&self) -> usize {
                0
            }
            fn world(&self) -> usize {
                2
            }
            fn backend(&self) -> &'static str {
                "f32-only"
            }
            fn all_reduce_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
                Ok(x.clone())
            }
            fn reduce_scatter_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
                Ok(x.clone())
            }
            fn all_gather(&mut self, x: &Tensor) -> CResult<Tensor> {
                Ok(x.clone())
            }
            fn all_gather_bytes(&mut self, b: &[u8]) -> CResult<Vec<Vec<u8>>> {
                Ok(vec![b.to_vec()])
            }
        }
        F32Only.set_reduce_dtype(ReduceDtype::F32).unwrap();
        let e = F32Only.set_reduce_dtype(ReduceDtype::Bf16).unwrap_err().to_string();
        assert!(e.contains("reduce_dtype = \"bf16\"") && e.contains("f32-only backend"), "{e}");
    }

    #[test]
    fn a_buffer_smaller_than_the_world_still_reduces() {
        let got = on_each(5, |c| {
            let x = Tensor::new(vec![c.rank() as f32 + 1.0; 3], &Device::Cpu).unwrap();
            c.all_reduce_sum(&x).unwrap().to_vec1::<f32>().unwrap()
        });
        assert!(got.iter().all(|g| g == &vec![15.0; 3]), "{got:?}");
    }

    #[test]
    fn mismatched_sizes_are_a_desync_error_not_garbage() {
        let got = on_each(3, |c| {
            let n = if c.rank() == 2 { 7 } else { 6 };
            c.all_reduce_sum(&Tensor::new(vec![1f32; n], &Device::Cpu).unwrap()).map_err(|e| e.to_string())
        });
        assert!(got.iter().any(|g| g.as_ref().is_err_and(|e| e.contains("different sizes"))), "{got:?}");
    }

    /// All-reduce time against world size at a fixed payload, on this host
    /// (`cargo test --release -p nf-worker tcp_allreduce_scaling -- --ignored --nocapture`).
    #[test]
    #[ignore = "a measurement, not a check"]
    fn tcp_allreduce_scaling() {
        let n: usize = std::env::var("NF_ALLREDUCE_ELEMS").ok().and_then(|s| s.parse().ok()).unwrap_or(4 << 20);
        for world in [2, 4, 8, 16] {
            let times = on_each(world, move |c| {
                let x = Tensor::new(data(c.rank(), n), &Device::Cpu).unwrap();
                c.all_reduce_sum(&x).unwrap();
                let t = Instant::now();
                for _ in 0..3 {
                    c.all_reduce_sum(&x).unwrap();
                }
                t.elapsed().as_secs_f64() / 3.0
            });
            let worst = times.iter().cloned().fold(0.0, f64::max);
            println!("world {world:2}: {:.1} MB f32 all-reduce {:.1} ms (slowest rank)", n as f64 * 4e-6, worst * 1e3);
        }
    }
}
