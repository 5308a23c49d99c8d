//! The step's phase times without waiting for the device inside the step.
//!
//! A wait after the forward left the card idle while the host sorted the
//! backward's graph and issued its first (small) kernels, and a wait after
//! the optimizer left it idle while the host issued the next step's first
//! ones. On CUDA the phases are instead timed by events recorded on the
//! compute stream and read once a later transfer (the gradient norm's) has
//! waited for them; on the CPU, where every op runs as it is issued, by the
//! host's clock.
//!
//! The wait after the optimizer goes only for a world of one with unsharded
//! state (`update::defers_step_end`), and the fully sharded step
//! (`shard = "full"`) keeps both: their gathers and reductions run on
//! other streams.
//!
//! `NF_SYNC_FORWARD=1` and `NF_SYNC_STEP_END=1` restore each wait (the
//! same bits either way: only when the host waits changes), so one device
//! call can time the step both ways.

use std::sync::OnceLock;
use std::time::Instant;

use candle_core::Device;

/// A point of the step: the host's instant and, on CUDA, an event recorded
/// on the compute stream there.
pub(super) struct Mark {
    at: Instant,
    #[cfg(feature = "cuda")]
    event: Option<cudarc::driver::CudaEvent>,
}

impl Mark {
    /// A mark now. On CUDA a timing event on the device's stream (a
    /// failure to record one falls back to the host's clock).
    pub(super) fn now(dev: &Device) -> Mark {
        #[cfg(not(feature = "cuda"))]
        let _ = dev;
        Mark {
            at: Instant::now(),
            #[cfg(feature = "cuda")]
            event: match dev {
                Device::Cuda(d) => {
                    d.cuda_stream().record_event(Some(cudarc::driver::sys::CUevent_flags::CU_EVENT_DEFAULT)).ok()
                }
                _ => None,
            },
        }
    }

    /// Seconds from `self` to `later`: the device's time between the two
    /// events where both exist (the caller has waited for `later` on the
    /// device, else this waits for it), else the host's.
    pub(super) fn seconds_to(&self, later: &Mark) -> f64 {
        #[cfg(feature = "cuda")]
        if let (Some(a), Some(b)) = (&self.event, &later.event) {
            if let Ok(ms) = a.elapsed_ms(b) {
                return ms as f64 / 1e3;
            }
        }
        later.at.saturating_duration_since(self.at).as_secs_f64()
    }
}

fn flag(name: &str) -> bool {
    std::env::var(name).is_ok_and(|v| v == "1")
}

/// Whether the host waits for the device after each forward
/// (`NF_SYNC_FORWARD=1`; off by default).
pub(super) fn sync_forward() -> bool {
    static F: OnceLock<bool> = OnceLock::new();
    *F.get_or_init(|| flag("NF_SYNC_FORWARD"))
}

/// Whether the host waits for the device after the optimizer
/// (`NF_SYNC_STEP_END=1`; off by default).
pub(crate) fn sync_step_end() -> bool {
    static F: OnceLock<bool> = OnceLock::new();
    *F.get_or_init(|| flag("NF_SYNC_STEP_END"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// On the CPU a mark is the host's clock: later marks are later, and
    /// the seconds between them are what passed.
    #[test]
    fn cpu_marks_time_by_the_host_clock() {
        let a = Mark::now(&Device::Cpu);
        std::thread::sleep(std::time::Duration::from_millis(20));
        let b = Mark::now(&Device::Cpu);
        let s = a.seconds_to(&b);
        assert!((0.019..1.0).contains(&s), "{s} s between marks 20 ms apart");
        assert_eq!(b.seconds_to(&a), 0.0, "an earlier mark is 0 s after a later one");
    }
}
