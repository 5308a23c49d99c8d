//! The ports the tests' children listen on.
//!
//! Port 0 (or `any`) wherever the child takes it, which is everywhere but
//! one script: the coordinator's rendezvous (`--rdzv-port 0`), its job
//! metrics (`--metrics-port any`), the workers' `/metrics`
//! (`metrics.port = "any"`: each rank reports the address it bound to the
//! coordinator, whose `prometheus-targets.json` lists them) and Prometheus
//! (`--web.listen-address=127.0.0.1:0`) bind a port the kernel picks and
//! print it; [`listening_addr`] reads our binaries' stable line,
//! `<who>: <what> listening on <addr>`:
//!
//! ```text
//! coordinator: rendezvous listening on 127.0.0.1:41234
//! coordinator: metrics listening on 127.0.0.1:39399
//! rank 1: metrics listening on 127.0.0.1:40401
//! ```
//!
//! Picked in advance where it cannot: deploy/slurm/train.sbatch derives the
//! rendezvous endpoint and the coordinator's target from the ports it is
//! given. Bind-and-release races: another test's pick or an outgoing
//! connection's ephemeral port can take the port before the child binds
//! it. [`Ports::reserve`] narrows that to nothing the tests do: ports below
//! the kernel's ephemeral range (no outgoing connection is given one), each
//! held by an OFD lock on a file that every test process of this host
//! shares, until dropped. A child that still finds one taken (a process
//! outside the tests) says "already in use"; [`retry_in_use`] then starts
//! it again on other ports.

use std::fs::File;
use std::net::SocketAddr;
use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicU32, Ordering};

/// What separates the prefix from the address in a listening line.
pub const LISTENING_ON: &str = " listening on ";

/// The lowest port [`Ports::reserve`] hands out: clear of the 9xxx
/// defaults (9399, 9400, Prometheus' 9090) a real job on this host may use.
const FLOOR: u16 = 20000;

/// Starts of a child on fresh ports before [`retry_in_use`] gives up: one
/// collision is already rare, five in a row mean something holds them all.
const ATTEMPTS: usize = 5;

/// A child found an address already in use; the line that said so.
#[derive(Clone, Debug)]
pub struct InUse(pub String);

/// The address of the first `<prefix> listening on <addr>` line of `text`
/// (anywhere in a line, so `[rank 0] ` tee prefixes and log prefixes do
/// not matter).
pub fn listening_addr(text: &str, prefix: &str) -> Option<SocketAddr> {
    let needle = format!("{prefix}{LISTENING_ON}");
    text.lines().find_map(|l| {
        let rest = &l[l.find(&needle)? + needle.len()..];
        rest.split_whitespace().next()?.parse().ok()
    })
}

/// The first line of `text` saying an address is already in use: the
/// kernel's EADDRINUSE ("Address already in use (os error 98)"), and the
/// coordinator's own "the rendezvous address ... is already in use".
pub fn said_in_use(text: &str) -> Option<String> {
    text.lines().find(|l| l.contains("already in use")).map(str::to_string)
}

/// `n` consecutive loopback ports, free when reserved and kept from every
/// other [`Ports::reserve`] on this host until dropped.
#[derive(Debug)]
pub struct Ports {
    base: u16,
    n: u16,
    /// Holds the OFD lock on bytes `base..base + n` of the shared file.
    _lock: File,
}

impl Ports {
    /// Reserves `n` consecutive ports (see the module doc).
    pub fn reserve(n: u16) -> Ports {
        static NEXT: AtomicU32 = AtomicU32::new(0);
        let (lo, hi) = pick_range();
        let span = u32::from(hi - lo) - u32::from(n);
        // spread test processes over the range, so they rarely contend
        let seed = std::process::id().wrapping_mul(2_654_435_761);
        let path = std::env::temp_dir().join("nf-testkit-ports.lock");
        for _ in 0..span.min(4000) {
            let base = lo + ((seed.wrapping_add(NEXT.fetch_add(u32::from(n.max(1)), Ordering::Relaxed))) % span) as u16;
            let file = std::fs::OpenOptions::new()
                .read(true)
                .write(true)
                .create(true)
                .truncate(false)
                .open(&path)
                .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            if !lock(&file, base, n) {
                continue; // another test holds some of them
            }
            let free = (0..n).all(|i| std::net::TcpListener::bind(("127.0.0.1", base + i)).is_ok());
            if free {
                return Ports { base, n, _lock: file };
            }
        }
        panic!("no {n} consecutive free ports in {lo}..{hi} on 127.0.0.1");
    }

    /// The first port.
    pub fn base(&self) -> u16 {
        self.base
    }

    /// Port `i` (0-based) of the `n`.
    pub fn port(&self, i: u16) -> u16 {
        assert!(i < self.n, "port {i} of {} reserved", self.n);
        self.base + i
    }
}

/// `[lo, hi)`: from [`FLOOR`] up to the kernel's ephemeral range, or above
/// it where that leaves more room.
fn pick_range() -> (u16, u16) {
    let text = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range").unwrap_or_default();
    let mut it = text.split_whitespace().filter_map(|w| w.parse::<u16>().ok());
    let (eph_lo, eph_hi) = match (it.next(), it.next()) {
        (Some(a), Some(b)) => (a, b),
        _ => (32768, 60999), // Linux's default
    };
    let below = eph_lo.saturating_sub(FLOOR);
    let above = u16::MAX - eph_hi.max(FLOOR);
    if below >= above {
        (FLOOR, eph_lo)
    } else {
        (eph_hi.max(FLOOR) + 1, u16::MAX)
    }
}

/// An OFD write lock on bytes `[base, base + n)` of `file`, without
/// waiting; false if another open file description holds any of them.
/// Released when `file` is closed (or the process ends).
fn lock(file: &File, base: u16, n: u16) -> bool {
    // SAFETY: a zeroed `flock` is a valid value; the fields are set below.
    let mut fl: libc::flock = unsafe { std::mem::zeroed() };
    fl.l_type = libc::F_WRLCK as libc::c_short;
    fl.l_whence = libc::SEEK_SET as libc::c_short;
    fl.l_start = libc::off_t::from(base);
    fl.l_len = libc::off_t::from(n);
    fl.l_pid = 0; // required by OFD locks
                  // SAFETY: fcntl on an open fd with a valid `flock`.
    unsafe { libc::fcntl(file.as_raw_fd(), libc::F_OFD_SETLK, &fl) == 0 }
}

/// Runs `attempt` on `n` freshly reserved ports until it does not report
/// an address in use (at most [`ATTEMPTS`] times); its result and the
/// ports, which stay reserved while the caller keeps them. `attempt`
/// starts the child, waits for its listening lines ([`crate::Proc::listening`])
/// and passes their `Err` on; whatever it started is dropped (killed) on a
/// retry.
pub fn retry_in_use<T>(n: u16, mut attempt: impl FnMut(&Ports) -> Result<T, InUse>) -> (T, Ports) {
    let mut seen = vec![];
    for _ in 0..ATTEMPTS {
        let ports = Ports::reserve(n);
        match attempt(&ports) {
            Ok(t) => return (t, ports),
            Err(InUse(line)) => {
                eprintln!("testkit: ports {}..{} taken ({line}); starting again on others", ports.base, ports.base + n);
                seen.push(line);
            }
        }
    }
    panic!("an address in use on each of {ATTEMPTS} attempts:\n{}", seen.join("\n"));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listening_lines_are_found_behind_any_prefix() {
        let text = "noise\n[rank 1] rank 1: metrics listening on 127.0.0.1:20001\ncoordinator: rendezvous listening on [::1]:41234";
        assert_eq!(listening_addr(text, "rank 1: metrics"), Some("127.0.0.1:20001".parse().unwrap()));
        assert_eq!(listening_addr(text, "coordinator: rendezvous"), Some("[::1]:41234".parse().unwrap()));
        assert_eq!(listening_addr(text, "rank 0: metrics"), None);
        assert_eq!(listening_addr("rank 11: metrics listening on 127.0.0.1:1", "rank 1: metrics"), None);
    }

    #[test]
    fn reserved_ports_are_exclusive_until_dropped() {
        let a = Ports::reserve(3);
        let b = Ports::reserve(3);
        let (ra, rb) = (a.base()..a.base() + 3, b.base()..b.base() + 3);
        assert!(ra.end <= rb.start || rb.end <= ra.start, "{ra:?} and {rb:?} overlap");
        // another open file description (as another test process has) cannot take them
        let other = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(std::env::temp_dir().join("nf-testkit-ports.lock"))
            .unwrap();
        assert!(!lock(&other, a.base(), 1));
        let base = a.base();
        drop(a);
        assert!(lock(&other, base, 3), "released on drop");
    }

    #[test]
    fn a_port_in_use_is_retried_on_others() {
        let mut tries = 0;
        let (first, ports) = retry_in_use(2, |p| {
            tries += 1;
            if tries == 1 {
                Err(InUse("Address already in use (os error 98)".into()))
            } else {
                Ok(p.base())
            }
        });
        assert_eq!((tries, first), (2, ports.base()));
        assert!(said_in_use("x\nmetrics endpoint 127.0.0.1:1: Address already in use (os error 98)").is_some());
    }
}
