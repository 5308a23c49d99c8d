//! The job driver: the one async loop that receives events (joins and
//! messages from the rendezvous server, child exits, signals, a 100 ms
//! tick), records them in [`JobState`] / [`RdzvState`], asks the pure
//! [`decide`] / [`admit`] what to do, and applies the answer (send
//! `Assign`/`Start`/`Stop`, spawn, signal). No policy lives here.
//!
//! `launch` mode owns the worker processes (spawned per generation);
//! `serve` mode only sees connections and waits for the scheduler to
//! restart workers after a `Stop`.
//!
//! A `Join` is authenticated before the driver keeps anything of it; a
//! refusal is answered on the connection's own channel and logged at most
//! once a second per reason ([`WarnLimiter`]). Every wake-up checks the gap
//! since the last one ([`coordinator_stalled`]): after the coordinator was
//! not running, the workers' heartbeat clocks restart instead of a worker
//! being blamed for the coordinator's silence.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use nf_worker::protocol::{CoordMsg, WorkerMsg};
use tokio::net::TcpListener;
use tokio::sync::mpsc;

use crate::admission::{admit, assign_ranks, authenticate, escape_control, ConnId, JoinRequest, RdzvConfig, RdzvState};
use crate::limits::{suppressed_note, WarnLimiter, WARN_INTERVAL};
use crate::metrics::{target_host, targets_json, write_atomic, JobMetrics, Target, TargetsPlan};
use crate::server::{spawn_acceptor, ConnEvent, Outgoing};
use crate::spawn::{spawn_worker, ChildExit, ChildHandle, SpawnSpec, WorkerCommand};
use crate::supervise::{
    coordinator_stalled, decide, describe_code, Cancel, Cause, Decision, JobState, Phase, SupervisorConfig, WorkerState,
};

/// How often the driver looks at the clock without an event
/// (torchrun's `--monitor-interval` default is 0.1 s).
pub const TICK: Duration = Duration::from_millis(100);

/// Authenticated joins that may wait for the next generation, per rank of
/// the world (a restarted worker, plus slack); more are refused.
pub const MAX_HELD_JOINS_PER_RANK: usize = 2;

/// Everything the driver receives.
#[derive(Debug)]
pub enum Event {
    Conn(ConnEvent),
    Exit(ChildExit),
    Signal(&'static str),
}

impl From<ConnEvent> for Event {
    fn from(e: ConnEvent) -> Self {
        Event::Conn(e)
    }
}

impl From<ChildExit> for Event {
    fn from(e: ChildExit) -> Self {
        Event::Exit(e)
    }
}

/// What the driver is to run.
pub struct Plan {
    pub sup: SupervisorConfig,
    pub token: String,
    pub job_id: String,
    /// `launch` mode: how to start workers, and the endpoint they dial.
    /// `None` = `serve` mode.
    pub launch: Option<(WorkerCommand, String)>,
    /// The Prometheus file_sd targets file, if one is written.
    pub targets: Option<TargetsPlan>,
    pub metrics: JobMetrics,
}

/// A connection that has sent a well-formed `Join`.
struct Conn {
    tx: mpsc::UnboundedSender<Outgoing>,
    peer: SocketAddr,
    req: JoinRequest,
    generation: u64,
    /// Assigned rank (after the world completed).
    rank: Option<usize>,
}

struct Driver {
    plan: Plan,
    rdzv_cfg: RdzvConfig,
    state: JobState,
    rdzv: RdzvState,
    conns: BTreeMap<ConnId, Conn>,
    /// Joins that arrived while the previous generation was stopping.
    deferred: Vec<ConnId>,
    /// `launch` mode: the current generation's processes, by rank.
    children: Vec<Option<ChildHandle>>,
    started: Instant,
    /// When the loop last woke (an event or a tick), for stall detection.
    last_wake_ms: u64,
    /// Refusal warnings, at most one per reason per second.
    refusals_log: WarnLimiter,
    events: mpsc::UnboundedSender<Event>,
    /// This generation's scrape targets, by rank, as their ranks report the
    /// address their `/metrics` bound: (the host it joined from, that
    /// address once reported).
    targets: BTreeMap<usize, (String, Option<SocketAddr>)>,
}

/// Runs the job on `listener` until it finishes; returns the exit code.
pub async fn run(listener: TcpListener, plan: Plan) -> i32 {
    let (tx, mut rx) = mpsc::unbounded_channel::<Event>();
    spawn_acceptor(listener, tx.clone());
    spawn_signal_listener(tx.clone());
    let world = plan.sup.world;
    let mut d = Driver {
        rdzv_cfg: RdzvConfig { token: plan.token.clone(), world },
        state: JobState::new(0),
        rdzv: RdzvState::new(0, None),
        conns: BTreeMap::new(),
        deferred: Vec::new(),
        children: Vec::new(),
        started: Instant::now(),
        last_wake_ms: 0,
        refusals_log: WarnLimiter::new(WARN_INTERVAL),
        events: tx,
        targets: BTreeMap::new(),
        plan,
    };
    d.begin_generation();
    d.last_wake_ms = d.now_ms();
    let mut tick = tokio::time::interval(TICK);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            ev = rx.recv() => {
                d.on_wake();
                match ev {
                    Some(ev) => d.on_event(ev),
                    None => unreachable!("the driver holds a sender"),
                }
            }
            _ = tick.tick() => d.on_wake(),
        }
        if let Some(code) = d.step() {
            // Let the writer tasks flush their last messages.
            tokio::time::sleep(Duration::from_millis(50)).await;
            return code;
        }
    }
}

fn spawn_signal_listener(tx: mpsc::UnboundedSender<Event>) {
    use tokio::signal::unix::{signal, SignalKind};
    for (kind, name) in [(SignalKind::terminate(), "SIGTERM"), (SignalKind::interrupt(), "SIGINT")] {
        let tx = tx.clone();
        match signal(kind) {
            Ok(mut s) => {
                tokio::spawn(async move {
                    while s.recv().await.is_some() {
                        if tx.send(Event::Signal(name)).is_err() {
                            return;
                        }
                    }
                });
            }
            Err(e) => tracing::warn!("cannot listen for {name}: {e}"),
        }
    }
}

impl Driver {
    fn now_ms(&self) -> u64 {
        self.started.elapsed().as_millis() as u64
    }

    fn world(&self) -> usize {
        self.plan.sup.world
    }

    // ---------------------------------------------------------------- events

    /// Before every event or tick: a long gap since the last wake-up means
    /// this process was not running, and the workers' silence is ours.
    fn on_wake(&mut self) {
        let now = self.now_ms();
        if let Some(why) = coordinator_stalled(self.last_wake_ms, now, &self.plan.sup) {
            tracing::warn!("{why}");
            self.state.reset_heartbeat_clocks(now);
        }
        self.last_wake_ms = now;
    }

    fn on_event(&mut self, ev: Event) {
        let now = self.now_ms();
        match ev {
            Event::Conn(ConnEvent::Joined { conn, peer, req, tx }) => {
                // Version, token and host first: a stranger's Join is answered
                // on its own channel and leaves nothing behind here.
                if let Err(refusal) = authenticate(&req, &self.rdzv_cfg) {
                    self.send_refusal(peer, &req, &tx, &refusal.to_string(), refusal.label());
                    return;
                }
                let generation = self.state.generation;
                self.conns.insert(conn, Conn { tx, peer, req, generation, rank: None });
                // Joins that cannot enter this generation but may enter the next
                // wait for it: while it stops or waits to restart, and (serve)
                // while it runs complete — a scheduler restarted a worker whose
                // failure we have not seen yet.
                let hold = match self.state.phase {
                    Phase::Stopping { .. } | Phase::RestartPending { .. } => true,
                    Phase::Rendezvous { .. } | Phase::Running { .. } => {
                        self.plan.launch.is_none() && self.rdzv.is_complete(self.world())
                    }
                    Phase::Finished { .. } => false,
                };
                if matches!(self.state.phase, Phase::Finished { .. }) {
                    self.refuse(conn, "the job has finished", "finished");
                } else if hold && self.deferred.len() >= MAX_HELD_JOINS_PER_RANK * self.world() {
                    self.refuse(conn, "too many joins are already waiting for the next generation", "full");
                } else if hold {
                    tracing::info!(%peer, "join held until generation {} starts", generation + 1);
                    // It belongs to the next generation: no Stop for it.
                    if let Some(c) = self.conns.get_mut(&conn) {
                        c.generation = generation + 1;
                    }
                    self.deferred.push(conn);
                } else {
                    self.try_admit(conn);
                }
            }
            Event::Conn(ConnEvent::Message { conn, msg }) => self.on_message(now, conn, msg),
            Event::Conn(ConnEvent::Disconnected { conn, reason }) => self.on_disconnect(now, conn, &reason),
            Event::Exit(x) => self.on_exit(now, x),
            Event::Signal(name) => {
                let count = self.state.cancel.as_ref().map_or(0, |c| c.count) + 1;
                tracing::warn!("received {name} ({count}): stopping the job");
                self.state.cancel = Some(Cancel { at_ms: now, signal: name.to_string(), count });
            }
        }
    }

    fn try_admit(&mut self, conn: ConnId) {
        let Some(c) = self.conns.get(&conn) else { return };
        match admit(&c.req, &self.rdzv, &self.rdzv_cfg) {
            Ok(a) => {
                let (peer, host, pid) = (c.peer, c.req.host.clone(), c.req.pid);
                let req = c.req.clone();
                self.rdzv.seat(conn, &req, a);
                self.state.joined = self.rdzv.seats.len();
                tracing::info!(
                    %peer,
                    "generation {}: {host:?} pid {pid} (local rank {}, rank {}) joined, {} of {}",
                    self.rdzv.generation,
                    req.local_rank,
                    a.rank.map_or("to be assigned".to_string(), |r| r.to_string()),
                    self.rdzv.seats.len(),
                    self.world()
                );
                if self.rdzv.is_complete(self.world()) {
                    self.assign_all();
                }
            }
            Err(refusal) => {
                let label = refusal.label();
                self.refuse(conn, &refusal.to_string(), label);
            }
        }
    }

    fn refuse(&mut self, conn: ConnId, reason: &str, label: &'static str) {
        if let Some(c) = self.conns.remove(&conn) {
            self.send_refusal(c.peer, &c.req, &c.tx, reason, label);
        }
    }

    /// Answers `Refused{reason}`, closes, counts; logs unless a refusal with
    /// this `label` was logged less than a second ago.
    fn send_refusal(
        &mut self,
        peer: SocketAddr,
        req: &JoinRequest,
        tx: &mpsc::UnboundedSender<Outgoing>,
        reason: &str,
        label: &'static str,
    ) {
        if let Some(n) = self.refusals_log.check(label, Instant::now()) {
            tracing::warn!(%peer, "refused join from {:?} pid {}: {reason}{}", req.host, req.pid, suppressed_note(n));
        }
        self.plan.metrics.refused.with_label_values(&[label]).inc();
        let _ = tx.send(Outgoing::Msg(CoordMsg::Refused { reason: reason.to_string() }));
        let _ = tx.send(Outgoing::Close);
    }

    /// The world is complete: deal out ranks and send `Assign`.
    fn assign_all(&mut self) {
        let now = self.now_ms();
        let ranks = assign_ranks(&self.rdzv.seats, self.world());
        let generation = self.rdzv.generation;
        self.targets.clear();
        for (seat, &rank) in self.rdzv.seats.iter().zip(&ranks) {
            if let Some(c) = self.conns.get_mut(&seat.conn) {
                c.rank = Some(rank);
                let _ = c.tx.send(Outgoing::Msg(CoordMsg::Assign {
                    rank,
                    world: ranks.len(),
                    generation,
                    job_id: self.plan.job_id.clone(),
                }));
                self.targets.insert(rank, (seat.host.clone(), None));
            }
        }
        if self.plan.launch.is_none() {
            self.state.workers = vec![WorkerState::started(now); self.world()];
        }
        tracing::info!("generation {generation}: all {} workers joined; ranks assigned", ranks.len());
        // no rank of this generation serves yet: drop the last one's targets
        self.write_targets();
    }

    /// Rank `rank` serves `/metrics` on `addr`: rewrites the targets file.
    fn on_metrics_addr(&mut self, rank: usize, addr: SocketAddr) {
        let Some(entry) = self.targets.get_mut(&rank) else { return };
        if addr.port() == 0 || entry.1.is_some() {
            tracing::warn!("ignoring a Metrics report of {addr} from rank {rank} (port 0, or a second report)");
            return;
        }
        entry.1 = Some(addr);
        self.write_targets();
    }

    /// The targets file: this generation's ranks that reported a port.
    fn write_targets(&self) {
        let Some(t) = &self.plan.targets else { return };
        let targets: Vec<Target> = self
            .targets
            .iter()
            .filter_map(|(&rank, (joined, addr))| {
                addr.map(|a| Target { rank, host: target_host(&a.ip().to_string(), joined), port: a.port() })
            })
            .collect();
        if let Err(e) = write_atomic(&t.path, &targets_json(&targets, &t.job)) {
            tracing::warn!("writing Prometheus targets {}: {e}", t.path.display());
        }
    }

    fn rank_of(&self, conn: ConnId) -> Option<usize> {
        self.conns.get(&conn).filter(|c| c.generation == self.state.generation).and_then(|c| c.rank)
    }

    fn send_to_rank(&self, rank: usize, msg: CoordMsg) {
        for c in self.conns.values() {
            if c.generation == self.state.generation && c.rank == Some(rank) {
                let _ = c.tx.send(Outgoing::Msg(msg.clone()));
            }
        }
    }

    fn on_message(&mut self, now: u64, conn: ConnId, msg: WorkerMsg) {
        let Some(rank) = self.rank_of(conn) else {
            if self.conns.contains_key(&conn) {
                tracing::debug!("ignoring {msg:?} from a connection without a rank in this generation");
            }
            return;
        };
        match msg {
            WorkerMsg::Bootstrap { data } => {
                if rank != 0 || !matches!(self.state.phase, Phase::Rendezvous { .. }) || self.state.workers.is_empty() {
                    tracing::warn!("ignoring Bootstrap from rank {rank} in phase {:?}", self.state.phase);
                    return;
                }
                for r in 0..self.world() {
                    self.send_to_rank(r, CoordMsg::Start { bootstrap: data.clone() });
                }
                self.state.phase = Phase::Running { since_ms: now };
                for w in &mut self.state.workers {
                    w.last_seen_ms = now;
                }
                tracing::info!("generation {}: Start sent to all {} workers", self.state.generation, self.world());
            }
            WorkerMsg::Heartbeat { rank: claimed, step } => {
                if claimed != rank {
                    tracing::warn!("rank {rank} sent a heartbeat claiming rank {claimed}; counted for rank {rank}");
                }
                if let Some(w) = self.state.workers.get_mut(rank) {
                    w.last_seen_ms = now;
                    w.step = step;
                }
                self.send_to_rank(rank, CoordMsg::Ack { step });
            }
            WorkerMsg::Metrics { rank: claimed, addr } => {
                if claimed != rank {
                    tracing::warn!(
                        "rank {rank} sent a Metrics report claiming rank {claimed}; counted for rank {rank}"
                    );
                }
                self.on_metrics_addr(rank, addr);
            }
            WorkerMsg::Done { exit_code, message, .. } => {
                let message = escape_control(&message);
                if exit_code == 0 {
                    tracing::info!("rank {rank} done: {message}");
                } else {
                    tracing::warn!(
                        "rank {rank} done with exit code {exit_code} ({}): {message}",
                        describe_code(exit_code)
                    );
                }
                if let Some(w) = self.state.workers.get_mut(rank) {
                    w.done = Some(exit_code);
                    if exit_code != 0 && w.ended_ms.is_none() {
                        w.ended_ms = Some(now);
                    }
                }
            }
            WorkerMsg::Join { .. } => tracing::warn!("ignoring a second Join from rank {rank}"),
        }
    }

    fn on_disconnect(&mut self, now: u64, conn: ConnId, reason: &str) {
        let Some(c) = self.conns.remove(&conn) else { return };
        self.deferred.retain(|&d| d != conn);
        if c.generation != self.state.generation {
            return;
        }
        match c.rank {
            None => {
                if self.rdzv.unseat(conn).is_some() {
                    self.state.joined = self.rdzv.seats.len();
                    tracing::info!(peer = %c.peer, "{:?} pid {} left before the world was complete ({reason})", c.req.host, c.req.pid);
                }
            }
            Some(rank) => {
                if self.plan.launch.is_some() {
                    // The process's exit (or its silence) tells.
                    tracing::debug!("rank {rank} closed its connection: {reason}");
                } else if let Some(w) = self.state.workers.get_mut(rank) {
                    w.alive = false;
                    if w.done.is_none() && w.ended_ms.is_none() {
                        w.ended_ms = Some(now);
                    }
                    if w.done.is_none()
                        && !matches!(self.state.phase, Phase::Stopping { .. } | Phase::RestartPending { .. })
                    {
                        tracing::warn!(peer = %c.peer, "rank {rank} lost its connection without reporting done: {reason}");
                    }
                }
            }
        }
    }

    fn on_exit(&mut self, now: u64, x: ChildExit) {
        if x.generation != self.state.generation {
            return;
        }
        let stopping = matches!(self.state.phase, Phase::Stopping { .. } | Phase::RestartPending { .. });
        if x.code == 0 {
            tracing::info!("rank {} (pid {}) exited with 0", x.rank, x.pid);
        } else if stopping {
            tracing::info!("rank {} (pid {}) exited with {} ({})", x.rank, x.pid, x.code, describe_code(x.code));
        } else {
            tracing::error!("rank {} (pid {}) exited with {} ({})", x.rank, x.pid, x.code, describe_code(x.code));
        }
        if let Some(w) = self.state.workers.get_mut(x.rank) {
            w.alive = false;
            w.exit = Some(x.code);
            if w.ended_ms.is_none() {
                w.ended_ms = Some(now);
            }
        }
        if let Some(slot) = self.children.get_mut(x.rank) {
            *slot = None;
        }
    }

    // ------------------------------------------------------------- decisions

    /// Applies decisions until there is nothing to do; `Some(code)` = exit.
    fn step(&mut self) -> Option<i32> {
        for _ in 0..16 {
            let now = self.now_ms();
            let (decision, why) = decide(now, &self.state, &self.plan.sup);
            match decision {
                Decision::Wait => break,
                Decision::ScheduleRestart { at_ms } => {
                    tracing::warn!("{why}");
                    self.state.phase = Phase::RestartPending { at_ms };
                }
                Decision::StartGeneration => {
                    tracing::warn!("{why}");
                    self.state.restarts += 1;
                    self.state.generation += 1;
                    self.plan.metrics.restarts.inc();
                    self.begin_generation();
                }
                Decision::StopAll { restart, cause } => {
                    tracing::error!("{why}");
                    self.stop_all(now, restart, cause);
                }
                Decision::Preempt => {
                    tracing::warn!("{why}");
                    self.state.cause = Some(Cause {
                        rank: None,
                        exit_code: nf_worker::exit::Exit::Preempted.code(),
                        what: why.clone(),
                        silent: false,
                    });
                    self.state.phase =
                        Phase::Stopping { since_ms: now, restart: false, terminated_ms: Some(now), killed_ms: None };
                    // SIGTERM alone: a Stop racing it would make workers skip their
                    // checkpoint. In `serve` the scheduler signals its workers itself
                    // (scancel, preemption, pod deletion); after kill_grace_ms the
                    // connections of those still running are closed.
                    self.signal_all(libc::SIGTERM);
                }
                Decision::Terminate => {
                    tracing::warn!("{why}");
                    if let Phase::Stopping { terminated_ms, .. } = &mut self.state.phase {
                        *terminated_ms = Some(now);
                    }
                    self.signal_all(libc::SIGTERM);
                    self.abandon_connections();
                }
                Decision::Kill => {
                    tracing::warn!("{why}");
                    if let Phase::Stopping { killed_ms, terminated_ms, .. } = &mut self.state.phase {
                        *killed_ms = Some(now);
                        terminated_ms.get_or_insert(now);
                    }
                    self.signal_all(libc::SIGKILL);
                    self.abandon_connections();
                }
                Decision::Finish { exit_code } => {
                    if exit_code == 0 {
                        tracing::info!("{why}");
                    } else {
                        tracing::error!("{why}; exit code {exit_code}");
                    }
                    self.state.phase = Phase::Finished { exit_code };
                    for c in self.conns.values() {
                        let _ = c.tx.send(Outgoing::Close);
                    }
                    self.update_metrics();
                    return Some(exit_code);
                }
            }
        }
        for (label, n) in self.refusals_log.flush(Instant::now()) {
            tracing::warn!(
                "{n} more refused joins ({label}) were not logged (at most one line per {WARN_INTERVAL:?} per reason)"
            );
        }
        self.update_metrics();
        None
    }

    fn update_metrics(&self) {
        let alive = if self.plan.launch.is_none() && self.state.workers.is_empty() {
            self.rdzv.seats.len()
        } else {
            self.state.alive()
        };
        self.plan.metrics.workers_alive.set(alive as i64);
        self.plan.metrics.generation.set(self.state.generation as i64);
    }

    /// Opens the rendezvous of `state.generation` and, in `launch` mode,
    /// spawns its workers; then admits the joins held while stopping.
    fn begin_generation(&mut self) {
        let now = self.now_ms();
        let generation = self.state.generation;
        self.state.phase = Phase::Rendezvous { since_ms: now };
        self.state.cause = None;
        self.state.joined = 0;
        self.state.workers.clear();
        self.rdzv = RdzvState::new(generation, None);
        // Old connections that are still open belong to a finished generation.
        for c in self.conns.values().filter(|c| c.generation < generation && c.rank.is_some()) {
            let _ = c.tx.send(Outgoing::Close);
        }
        if let Some((cmd, endpoint)) = self.plan.launch.clone() {
            let mut pids = BTreeMap::new();
            self.children.clear();
            for rank in 0..self.world() {
                let spec = SpawnSpec {
                    rank,
                    world: self.world(),
                    generation,
                    restarts: self.state.restarts,
                    endpoint: endpoint.clone(),
                    token: self.plan.token.clone(),
                };
                let mut w = WorkerState::started(now);
                match spawn_worker(&cmd, &spec, self.events.clone()) {
                    Ok(h) => {
                        pids.insert(rank, h.pid);
                        self.children.push(Some(h));
                    }
                    Err(e) => {
                        tracing::error!("generation {generation}: cannot start rank {rank}: {e}");
                        w.alive = false;
                        w.exit = Some(nf_worker::exit::Exit::Usage.code());
                        w.ended_ms = Some(now);
                        self.children.push(None);
                    }
                }
                self.state.workers.push(w);
            }
            tracing::info!(
                "generation {generation}: started {} workers (pids {:?}), logs in {}",
                self.world(),
                pids.values().collect::<Vec<_>>(),
                cmd.log_dir.display()
            );
            self.rdzv.expected_pids = Some(pids);
        }
        for conn in std::mem::take(&mut self.deferred) {
            if let Some(c) = self.conns.get_mut(&conn) {
                c.generation = generation;
                self.try_admit(conn);
            }
        }
    }

    fn stop_all(&mut self, now: u64, restart: bool, cause: Cause) {
        let reason = cause.what.clone();
        if cause.silent {
            if let Some(rank) = cause.rank {
                // A stopped or hung process ignores SIGTERM: SIGKILL at once.
                if let Some(Some(h)) = self.children.get(rank) {
                    tracing::warn!("SIGKILL to silent rank {rank} (pid {})", h.pid);
                    h.signal(libc::SIGKILL);
                }
                if self.plan.launch.is_none() {
                    self.close_rank(rank);
                }
            }
        }
        self.state.cause = Some(cause);
        self.state.phase = Phase::Stopping { since_ms: now, restart, terminated_ms: None, killed_ms: None };
        self.stop_connections(&reason, true);
    }

    /// Sends `Stop{reason}` to every connection of this generation; workers
    /// not yet assigned are also closed (`close_unassigned`).
    fn stop_connections(&mut self, reason: &str, close_unassigned: bool) {
        let generation = self.state.generation;
        for c in self.conns.values().filter(|c| c.generation == generation) {
            let _ = c.tx.send(Outgoing::Msg(CoordMsg::Stop { reason: reason.to_string() }));
            if c.rank.is_none() && close_unassigned {
                let _ = c.tx.send(Outgoing::Close);
            }
        }
    }

    fn close_rank(&mut self, rank: usize) {
        let generation = self.state.generation;
        for c in self.conns.values().filter(|c| c.generation == generation && c.rank == Some(rank)) {
            let _ = c.tx.send(Outgoing::Close);
        }
        if let Some(w) = self.state.workers.get_mut(rank) {
            w.alive = false;
        }
    }

    /// `serve` mode's SIGTERM/SIGKILL: close the connections and stop
    /// waiting for them (the scheduler owns the processes).
    fn abandon_connections(&mut self) {
        if self.plan.launch.is_some() {
            return;
        }
        for rank in 0..self.state.workers.len() {
            if self.state.workers[rank].alive {
                self.close_rank(rank);
            }
        }
    }

    fn signal_all(&self, sig: i32) {
        for h in self.children.iter().flatten() {
            h.signal(sig);
        }
    }
}
