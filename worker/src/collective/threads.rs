//! In-process collectives: ranks are threads sharing one [`ThreadGroup`].
//!
//! Each operation is a rendezvous: every rank deposits its buffer, waits
//! until all `world` have, computes its own output from all buffers (sum in
//! rank order), then leaves; the last to leave resets the slot. A rank that
//! fails calls [`ThreadGroup::abort`] so that the others stop waiting at
//! once instead of timing out.

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use candle_core::Tensor;

use super::{host_f32, round_bf16, sum_in_rank_order, to_tensor, CResult, Collective, CollectiveError, ReduceDtype};

#[derive(Clone, Debug)]
enum Payload {
    F32(Arc<Vec<f32>>),
    Bytes(Arc<Vec<u8>>),
}

#[derive(Debug, Default)]
struct Slot {
    seq: u64,
    op: &'static str,
    bufs: Vec<Option<Payload>>,
    arrived: usize,
    departed: usize,
    /// true while ranks are reading the buffers of `seq`.
    draining: bool,
    aborted: Option<String>,
}

/// Shared state of one group of thread ranks.
#[derive(Debug)]
pub struct ThreadGroup {
    world: usize,
    timeout: Duration,
    slot: Mutex<Slot>,
    cv: Condvar,
}

impl ThreadGroup {
    pub fn new(world: usize, timeout: Duration) -> Arc<Self> {
        Arc::new(Self {
            world,
            timeout,
            slot: Mutex::new(Slot { bufs: vec![None; world], ..Default::default() }),
            cv: Condvar::new(),
        })
    }

    /// The member handle of `rank`.
    pub fn member(self: &Arc<Self>, rank: usize) -> ThreadCollective {
        assert!(rank < self.world);
        ThreadCollective { group: self.clone(), rank, seq: 0, reduce: ReduceDtype::F32 }
    }

    /// Makes every current and future operation fail with `reason`.
    pub fn abort(&self, reason: &str) {
        let mut s = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        if s.aborted.is_none() {
            s.aborted = Some(reason.to_string());
        }
        self.cv.notify_all();
    }

    fn exchange(&self, rank: usize, seq: u64, op: &'static str, mine: Payload) -> CResult<Vec<Payload>> {
        let deadline = Instant::now() + self.timeout;
        let err_abort = |reason: &str| CollectiveError::Aborted { rank, op, seq, reason: reason.to_string() };
        let mut s = self.slot.lock().unwrap_or_else(|p| p.into_inner());
        // wait for the previous operation's readers to leave
        while s.draining {
            if let Some(r) = &s.aborted {
                return Err(err_abort(r));
            }
            s = self.wait(s, deadline, rank, seq, op, "previous operation to drain")?;
        }
        if let Some(r) = &s.aborted {
            return Err(err_abort(r));
        }
        if s.arrived == 0 {
            s.seq = seq;
            s.op = op;
        } else if s.seq != seq || s.op != op {
            let (exp, got) = (format!("{} #{}", s.op, s.seq), format!("{op} #{seq}"));
            s.aborted = Some(format!("rank {rank} desynchronised"));
            self.cv.notify_all();
            return Err(CollectiveError::Desync { rank, peer: rank, expected: exp, got });
        }
        s.bufs[rank] = Some(mine);
        s.arrived += 1;
        if s.arrived == self.world {
            s.draining = true;
            self.cv.notify_all();
        }
        while !(s.draining && s.seq == seq) {
            if let Some(r) = &s.aborted {
                return Err(err_abort(r));
            }
            let missing: Vec<usize> = (0..self.world).filter(|&r| s.bufs[r].is_none()).collect();
            s = self.wait(s, deadline, rank, seq, op, &format!("ranks {missing:?}"))?;
        }
        let all: Vec<Payload> = s.bufs.iter().map(|b| b.clone().expect("all arrived")).collect();
        s.departed += 1;
        if s.departed == self.world {
            s.bufs.iter_mut().for_each(|b| *b = None);
            s.arrived = 0;
            s.departed = 0;
            s.draining = false;
            self.cv.notify_all();
        }
        Ok(all)
    }

    fn wait<'a>(
        &self,
        guard: std::sync::MutexGuard<'a, Slot>,
        deadline: Instant,
        rank: usize,
        seq: u64,
        op: &'static str,
        waiting_for: &str,
    ) -> CResult<std::sync::MutexGuard<'a, Slot>> {
        let now = Instant::now();
        if now >= deadline {
            return Err(CollectiveError::Timeout {
                rank,
                op,
                seq,
                waited: self.timeout,
                waiting_for: waiting_for.into(),
            });
        }
        let (g, _) = self.cv.wait_timeout(guard, deadline - now).unwrap_or_else(|p| p.into_inner());
        Ok(g)
    }
}

/// One rank's handle on a [`ThreadGroup`].
#[derive(Debug)]
pub struct ThreadCollective {
    group: Arc<ThreadGroup>,
    rank: usize,
    seq: u64,
    reduce: ReduceDtype,
}

impl ThreadCollective {
    /// Every rank's buffer for a reduction, as the wire of `reduce` would
    /// carry it (bf16: rounded, the arithmetic of the TCP backend's bf16).
    fn reduce_inputs(&mut self, op: &'static str, x: &Tensor) -> CResult<Vec<Arc<Vec<f32>>>> {
        let bufs = self.f32_exchange(op, x)?;
        Ok(match self.reduce {
            ReduceDtype::F32 => bufs,
            ReduceDtype::Bf16 => bufs
                .into_iter()
                .map(|b| {
                    let mut v = b.as_ref().clone();
                    round_bf16(&mut v);
                    Arc::new(v)
                })
                .collect(),
        })
    }

    /// A reduction's result as it travels back (bf16: rounded).
    fn reduce_output(&self, mut v: Vec<f32>) -> Vec<f32> {
        if self.reduce == ReduceDtype::Bf16 {
            round_bf16(&mut v);
        }
        v
    }

    pub fn group(&self) -> &Arc<ThreadGroup> {
        &self.group
    }

    fn f32_exchange(&mut self, op: &'static str, x: &Tensor) -> CResult<Vec<Arc<Vec<f32>>>> {
        self.seq += 1;
        let all = self.group.exchange(self.rank, self.seq, op, Payload::F32(Arc::new(host_f32(x)?)))?;
        let bufs: Vec<Arc<Vec<f32>>> = all
            .into_iter()
            .map(|p| match p {
                Payload::F32(v) => v,
                Payload::Bytes(_) => unreachable!("op and seq match"),
            })
            .collect();
        if let Some((peer, b)) = bufs.iter().enumerate().find(|(_, b)| b.len() != bufs[self.rank].len()) {
            return Err(CollectiveError::Desync {
                rank: self.rank,
                peer,
                expected: format!("{op} of {} elements", bufs[self.rank].len()),
                got: format!("{} elements", b.len()),
            });
        }
        Ok(bufs)
    }
}

impl Collective for ThreadCollective {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world(&self) -> usize {
        self.group.world
    }
    fn backend(&self) -> &'static str {
        "threads"
    }
    fn overlappable(&mut self) -> Option<&mut (dyn Collective + Send)> {
        Some(self)
    }

    fn set_reduce_dtype(&mut self, dtype: ReduceDtype) -> CResult<()> {
        self.reduce = dtype;
        Ok(())
    }

    fn all_reduce_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        let bufs = self.reduce_inputs("all_reduce", x)?;
        let refs: Vec<&[f32]> = bufs.iter().map(|b| b.as_slice()).collect();
        to_tensor(self.reduce_output(sum_in_rank_order(&refs, 0..refs[0].len())), x.device())
    }

    fn reduce_scatter_sum(&mut self, x: &Tensor) -> CResult<Tensor> {
        let (n, w) = (x.elem_count(), self.world());
        if n % w != 0 {
            return Err(CollectiveError::Indivisible { rank: self.rank, op: "reduce_scatter", len: n, world: w });
        }
        let bufs = self.reduce_inputs("reduce_scatter", x)?;
        let refs: Vec<&[f32]> = bufs.iter().map(|b| b.as_slice()).collect();
        let k = n / w;
        to_tensor(self.reduce_output(sum_in_rank_order(&refs, self.rank * k..(self.rank + 1) * k)), x.device())
    }

    fn all_gather(&mut self, x: &Tensor) -> CResult<Tensor> {
        let bufs = self.f32_exchange("all_gather", x)?;
        let out: Vec<f32> = bufs.iter().flat_map(|b| b.iter().copied()).collect();
        to_tensor(out, x.device())
    }

    fn all_gather_bytes(&mut self, bytes: &[u8]) -> CResult<Vec<Vec<u8>>> {
        self.seq += 1;
        let all =
            self.group.exchange(self.rank, self.seq, "all_gather_bytes", Payload::Bytes(Arc::new(bytes.to_vec())))?;
        Ok(all
            .into_iter()
            .map(|p| match p {
                Payload::Bytes(b) => b.as_ref().clone(),
                Payload::F32(_) => unreachable!("op and seq match"),
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn run<F, T>(world: usize, f: F) -> Vec<T>
    where
        F: Fn(ThreadCollective) -> T + Send + Sync + 'static,
        T: Send + 'static,
    {
        let g = ThreadGroup::new(world, Duration::from_secs(10));
        let f = Arc::new(f);
        let hs: Vec<_> = (0..world)
            .map(|r| {
                let (m, f) = (g.member(r), f.clone());
                std::thread::spawn(move || f(m))
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    }

    #[test]
    fn reduce_scatter_gather_agree_with_all_reduce() {
        let out = run(3, |mut c| {
            let r = c.rank() as f32;
            let x = Tensor::new(&[r, 1.0 + r, 2.0 * r, 0.5, 7.0, r * r], &Device::Cpu).unwrap();
            let ar = c.all_reduce_sum(&x).unwrap().to_vec1::<f32>().unwrap();
            let rs = c.reduce_scatter_sum(&x).unwrap();
            let ag = c.all_gather(&rs).unwrap().to_vec1::<f32>().unwrap();
            let bytes = c.all_gather_bytes(&[c.rank() as u8; 2]).unwrap();
            (ar, ag, bytes)
        });
        let expect = vec![3.0, 6.0, 6.0, 1.5, 21.0, 5.0];
        for (ar, ag, bytes) in out {
            assert_eq!(ar, expect);
            assert_eq!(ag, expect);
            assert_eq!(bytes, vec![vec![0, 0], vec![1, 1], vec![2, 2]]);
        }
    }

    #[test]
    fn a_missing_rank_times_out_with_its_number() {
        let g = ThreadGroup::new(2, Duration::from_millis(200));
        let mut c0 = g.member(0);
        let e = c0.barrier().unwrap_err().to_string();
        assert!(e.contains("timed out") && e.contains("[1]"), "{e}");
    }

    #[test]
    fn abort_wakes_waiting_ranks() {
        let g = ThreadGroup::new(2, Duration::from_secs(30));
        let mut c0 = g.member(0);
        let g2 = g.clone();
        let t = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(100));
            g2.abort("rank 1 failed: boom");
        });
        let t0 = Instant::now();
        let e = c0.barrier().unwrap_err().to_string();
        t.join().unwrap();
        assert!(e.contains("boom") && t0.elapsed() < Duration::from_secs(5), "{e}");
    }
}
