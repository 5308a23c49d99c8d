//! Child processes with their stdout and stderr collected by threads, run
//! to completion or followed while they run; and waiting for a condition.

use std::io::{BufRead, BufReader, Read};
use std::net::SocketAddr;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::ports::{listening_addr, said_in_use, InUse};

/// Lines of each stream [`Proc::dump`] shows (the last ones).
const DUMP_LINES: usize = 200;

/// A child process whose stdout and stderr are collected by threads; killed
/// when dropped unless it has exited.
pub struct Proc {
    child: Child,
    /// The command as shown in failure messages.
    pub cmdline: String,
    out: Arc<Mutex<Vec<String>>>,
    err: Arc<Mutex<Vec<String>>>,
    code: Option<i32>,
}

fn collect<R: Read + Send + 'static>(r: R, into: Arc<Mutex<Vec<String>>>) {
    std::thread::spawn(move || {
        for line in BufReader::new(r).lines().map_while(Result::ok) {
            into.lock().unwrap().push(line);
        }
    });
}

impl Proc {
    /// Spawns `cmd` with stdin closed and stdout and stderr captured;
    /// `cmdline` is how failure messages show it.
    pub fn spawn(cmd: &mut Command, cmdline: &str) -> Proc {
        cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
        let mut child = cmd.spawn().unwrap_or_else(|e| panic!("spawning {cmdline}: {e}"));
        let (out, err) = (Arc::new(Mutex::new(vec![])), Arc::new(Mutex::new(vec![])));
        collect(child.stdout.take().unwrap(), out.clone());
        collect(child.stderr.take().unwrap(), err.clone());
        Proc { child, cmdline: cmdline.to_string(), out, err, code: None }
    }

    /// Starts `bin <args>` with `envs` added and `RUST_LOG=info` (the tests
    /// read info lines); the shown command names the variables, not their
    /// values (tokens).
    pub fn start(bin: &Path, args: &[&str], envs: &[(&str, &str)]) -> Proc {
        let mut cmd = Command::new(bin);
        cmd.args(args).env("RUST_LOG", "info");
        for (k, v) in envs {
            cmd.env(k, v);
        }
        let env_names: Vec<String> = envs.iter().map(|(k, _)| format!("{k}=…")).collect();
        let cmdline = format!("{} {} {}", env_names.join(" "), bin.display(), args.join(" "));
        Proc::spawn(&mut cmd, &cmdline)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Its stdout so far.
    pub fn stdout(&self) -> String {
        self.out.lock().unwrap().join("\n")
    }

    /// Its stderr so far.
    pub fn stderr(&self) -> String {
        self.err.lock().unwrap().join("\n")
    }

    /// The command, its stdout and stderr so far (the last 200 lines of each).
    pub fn dump(&self) -> String {
        let tail = |v: &Arc<Mutex<Vec<String>>>| {
            let v = v.lock().unwrap();
            v[v.len().saturating_sub(DUMP_LINES)..].join("\n")
        };
        format!("command: {}\n--- stdout ---\n{}\n--- stderr ---\n{}", self.cmdline, tail(&self.out), tail(&self.err))
    }

    fn wait_in(&self, which: &Arc<Mutex<Vec<String>>>, needle: &str, within: Duration) -> String {
        let t = Instant::now();
        loop {
            if let Some(l) = which.lock().unwrap().iter().find(|l| l.contains(needle)) {
                return l.clone();
            }
            if t.elapsed() > within {
                panic!("no output line containing {needle:?} within {within:?}\n{}", self.dump());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The first stdout line containing `needle`; panics with the dump after `within`.
    pub fn wait_stdout(&self, needle: &str, within: Duration) -> String {
        self.wait_in(&self.out, needle, within)
    }

    /// The first stderr line containing `needle`; panics with the dump after `within`.
    pub fn wait_stderr(&self, needle: &str, within: Duration) -> String {
        self.wait_in(&self.err, needle, within)
    }

    /// The address of this process's `<prefix> listening on ADDR` line
    /// (`"coordinator: rendezvous"`, `"rank 1: metrics"`), on stderr or
    /// stdout; `Err` if it says instead that an address is already in use.
    pub fn listening(&mut self, prefix: &str, within: Duration) -> Result<SocketAddr, InUse> {
        let (out, err) = (self.out.clone(), self.err.clone());
        self.listening_in(prefix, within, move || {
            format!("{}\n{}", err.lock().unwrap().join("\n"), out.lock().unwrap().join("\n"))
        })
    }

    /// As [`listening`](Self::listening), in `text()`: a log file that this
    /// process's children write (a rank's log). Panics with the dump if the
    /// process exits without either line, or after `within`.
    pub fn listening_in(
        &mut self,
        prefix: &str,
        within: Duration,
        text: impl Fn() -> String,
    ) -> Result<SocketAddr, InUse> {
        let t = Instant::now();
        loop {
            let exited = self.try_exit();
            // read after the exit check: what it printed before exiting is in
            let s = text();
            if let Some(addr) = listening_addr(&s, prefix) {
                return Ok(addr);
            }
            if let Some(line) = said_in_use(&s) {
                return Err(InUse(line));
            }
            if let Some(code) = exited {
                panic!("exited with {code} before a {prefix:?} listening line\n{}\n--- watched ---\n{s}", self.dump());
            }
            if t.elapsed() > within {
                panic!("no {prefix:?} listening line within {within:?}\n{}\n--- watched ---\n{s}", self.dump());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// The exit code, if it has exited.
    pub fn try_exit(&mut self) -> Option<i32> {
        if self.code.is_none() {
            if let Some(st) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(100)); // let the readers drain
                self.code = Some(st.code().unwrap_or(-1));
            }
        }
        self.code
    }

    /// Waits for the exit code; kills it and panics with the dump after `within`.
    pub fn wait_exit(&mut self, within: Duration) -> i32 {
        let t = Instant::now();
        loop {
            if let Some(c) = self.try_exit() {
                return c;
            }
            if t.elapsed() > within {
                let _ = self.child.kill();
                panic!("did not exit within {within:?}\n{}", self.dump());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Sends `sig` to the process (not to its children); nothing once it
    /// has been reaped (its pid may be another process's by then).
    pub fn signal(&self, sig: i32) {
        if self.code.is_none() {
            // SAFETY: kill(2) on our own child's pid, not yet reaped.
            unsafe { libc::kill(self.child.id() as i32, sig) };
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.code.is_none() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Runs `cmd` (stdin closed) to completion within `within`; returns (exit
/// code, stdout, stderr). Kills it and panics with its output after `within`.
pub fn run(cmd: &mut Command, within: Duration) -> (i32, String, String) {
    let shown = format!("{cmd:?}");
    let mut p = Proc::spawn(cmd, &shown);
    let code = p.wait_exit(within);
    (code, p.stdout(), p.stderr())
}

/// Runs `cmd` and panics with its output unless it exits 0; returns stdout.
pub fn run_ok(cmd: &mut Command, within: Duration) -> String {
    let shown = format!("{cmd:?}");
    let (code, out, err) = run(cmd, within);
    assert_eq!(code, 0, "command: {shown}\nexit code {code}\n--- stdout ---\n{out}\n--- stderr ---\n{err}");
    out
}

/// Waits until `cond` holds, checking every 50 ms; panics with `what` and `dump()` after `within`.
pub fn wait_for(what: &str, within: Duration, dump: impl Fn() -> String, mut cond: impl FnMut() -> bool) {
    let t = Instant::now();
    while !cond() {
        assert!(t.elapsed() < within, "waited {within:?} for {what}\n{}", dump());
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Sends `sig` to `pid` (a worker of a test's coordinator) and asserts it was delivered.
pub fn signal(pid: u32, sig: i32) {
    // SAFETY: kill(2) on a process this test started, directly or through a coordinator.
    assert_eq!(unsafe { libc::kill(pid as i32, sig) }, 0, "kill({pid}, {sig})");
}
