//! Who this process is in the job, read from the environment its launcher
//! set: rank, world size, local rank, the rendezvous endpoint and the job
//! token.
//!
//! [`LaunchEnv::detect`] is a pure function of a variable map, so every
//! launcher's layout is unit-tested with synthetic maps;
//! [`LaunchEnv::from_process`] feeds it the real environment.
//!
//! Sources, highest precedence first (each field is taken from the first
//! source that sets it):
//!
//! | field | `coordinator` (ours) | torchrun / Kubeflow (`PET_*`) | Slurm | Kubernetes Indexed Job |
//! |---|---|---|---|---|
//! | rank | `NF_RANK` | `RANK`, else `PET_NODE_RANK·PET_NPROC_PER_NODE + LOCAL_RANK` | `SLURM_PROCID` | `JOB_COMPLETION_INDEX·local_world + local_rank` |
//! | world | `NF_WORLD_SIZE` | `WORLD_SIZE`, else `PET_NNODES·PET_NPROC_PER_NODE` | `SLURM_NTASKS` | — (the coordinator knows) |
//! | local rank | `NF_LOCAL_RANK` | `LOCAL_RANK` | `SLURM_LOCALID` | 0 |
//! | local world | `NF_LOCAL_WORLD_SIZE` | `LOCAL_WORLD_SIZE`, `PET_NPROC_PER_NODE` | `SLURM_NTASKS_PER_NODE` | 1 |
//! | node rank | `NF_NODE_RANK` | `GROUP_RANK`, `PET_NODE_RANK` | `SLURM_NODEID` | `JOB_COMPLETION_INDEX` |
//! | rendezvous | `NF_RDZV_ENDPOINT` | `MASTER_ADDR:MASTER_PORT` (`PET_MASTER_*`)¹ | first host of `SLURM_JOB_NODELIST`:29400 | — (set `NF_RDZV_ENDPOINT`) |
//! | host | `NF_HOST` | — | `SLURMD_NODENAME` | `HOSTNAME` |
//! | restarts | `NF_RESTART_COUNT` | `TORCHELASTIC_RESTART_COUNT` | `SLURM_RESTART_COUNT` | — |
//!
//! ¹ Under a real torchrun agent (`TORCHELASTIC_RUN_ID` is set) `MASTER_PORT`
//! is the agent's own c10d store, so the rendezvous defaults to
//! `MASTER_ADDR:29400` instead, where `coordinator serve` listens by default.
//!
//! A derived (not `NF_RDZV_ENDPOINT`) endpoint is used only when the world is
//! not known to be 1, so a one-task `srun worker train` runs standalone.
//! `LOCAL_RANK` on its own does not make a torchrun launch (our coordinator
//! sets it too); torchrun is recognised by `RANK`, `WORLD_SIZE`,
//! `GROUP_RANK` or any `PET_NNODES`/`PET_NODE_RANK`/`PET_NPROC_PER_NODE`.
//!
//! Errors name the variables and their values (`RANK=3 but WORLD_SIZE=2`).

use std::collections::HashMap;

use thiserror::Error;

/// Default rendezvous port: torchrun's c10d rendezvous default, and the port
/// `coordinator serve` binds unless told otherwise.
pub const DEFAULT_RDZV_PORT: u16 = 29400;

/// Largest hostlist we expand: far above any real allocation, small enough
/// that a corrupt `node[0-999999999]` cannot exhaust memory.
pub const MAX_HOSTLIST_HOSTS: usize = 1 << 16;

/// Which launcher decided this process's rank.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Source {
    /// `coordinator launch` (or explicit `NF_*` variables), or a
    /// coordinator that assigns the rank at rendezvous.
    Coordinator,
    /// torchrun / torchelastic, or a Kubeflow operator's `PET_*` variables.
    Torchrun,
    /// Slurm (`srun`, one task per GPU).
    Slurm,
    /// A Kubernetes Indexed Job (`JOB_COMPLETION_INDEX`).
    Kubernetes,
    /// No launcher: a single process on its own.
    Standalone,
}

/// The result of [`LaunchEnv::detect`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LaunchEnv {
    /// Which launcher's variables gave the rank (see [`Source`]).
    pub source: Source,
    /// Global rank requested by the launcher; `None` = the coordinator assigns it.
    pub rank: Option<usize>,
    /// World size the launcher expects; `None` = unknown (the coordinator knows).
    pub world: Option<usize>,
    /// Rank on this host (GPU index). 0 when unset.
    pub local_rank: usize,
    /// Processes on this host. 1 when unset.
    pub local_world: usize,
    /// Index of this host among the job's hosts, when the launcher says.
    pub node_rank: Option<usize>,
    /// This host's name, as the launcher knows it (`localhost` if nobody says).
    pub host: String,
    /// `host:port` of the coordinator's rendezvous server; `None` = standalone.
    pub rdzv_endpoint: Option<String>,
    /// The job token the coordinator expects (`NF_JOB_TOKEN`).
    pub job_token: Option<String>,
    /// How many times the job has been restarted (0 on the first run).
    pub restart_count: u32,
}

/// A variable that cannot be used, or variables that contradict each other.
#[derive(Clone, Debug, PartialEq, Eq, Error)]
pub enum EnvError {
    #[error("{var}={value:?} is not {expected}")]
    Parse { var: &'static str, value: String, expected: &'static str },
    /// Two values that cannot both hold, e.g. `RANK=3 but WORLD_SIZE=2`.
    #[error("{0}")]
    Inconsistent(String),
    #[error("{var}={value:?} is not a valid Slurm hostlist: {why}")]
    Hostlist { var: &'static str, value: String, why: String },
    /// A variable the detected layout needs is missing.
    #[error("{0}")]
    Missing(String),
}

/// A value and the variables it came from, for error messages.
#[derive(Clone, Debug)]
struct Origin<T> {
    value: T,
    from: String,
}

fn origin<T>(value: T, from: impl Into<String>) -> Origin<T> {
    Origin { value, from: from.into() }
}

/// A non-empty, trimmed variable.
fn get<'a>(vars: &'a HashMap<String, String>, name: &str) -> Option<&'a str> {
    vars.get(name).map(|v| v.trim()).filter(|v| !v.is_empty())
}

/// A non-negative integer variable.
fn num(vars: &HashMap<String, String>, name: &'static str) -> Result<Option<Origin<usize>>, EnvError> {
    match get(vars, name) {
        None => Ok(None),
        Some(v) => v.parse::<usize>().map(|n| Some(origin(n, format!("{name}={n}")))).map_err(|_| EnvError::Parse {
            var: name,
            value: v.to_string(),
            expected: "a non-negative integer",
        }),
    }
}

/// The first `Some` in precedence order.
fn first<T>(options: impl IntoIterator<Item = Option<T>>) -> Option<T> {
    options.into_iter().flatten().next()
}

/// torchrun's `PET_NNODES` may be `MIN:MAX` (elastic); we need a fixed count.
fn pet_nnodes(vars: &HashMap<String, String>) -> Result<Option<Origin<usize>>, EnvError> {
    let Some(v) = get(vars, "PET_NNODES") else { return Ok(None) };
    let bad = || EnvError::Parse {
        var: "PET_NNODES",
        value: v.to_string(),
        expected: "a node count (N, or N:N; elastic MIN:MAX ranges are not supported)",
    };
    let n = match v.split_once(':') {
        None => v.parse::<usize>().map_err(|_| bad())?,
        Some((lo, hi)) => {
            let (lo, hi) = (lo.parse::<usize>().map_err(|_| bad())?, hi.parse::<usize>().map_err(|_| bad())?);
            if lo != hi {
                return Err(bad());
            }
            lo
        }
    };
    Ok(Some(origin(n, format!("PET_NNODES={v}"))))
}

/// Slurm's `SLURM_NTASKS_PER_NODE` / `SLURM_TASKS_PER_NODE` look like `4`,
/// `4(x2)` or `2(x3),1`; the leading count is this layout's per-node count.
fn slurm_tasks_per_node(vars: &HashMap<String, String>) -> Result<Option<Origin<usize>>, EnvError> {
    let Some(v) = get(vars, "SLURM_NTASKS_PER_NODE") else { return Ok(None) };
    let lead: String = v.chars().take_while(|c| c.is_ascii_digit()).collect();
    lead.parse::<usize>().map(|n| Some(origin(n, format!("SLURM_NTASKS_PER_NODE={v}")))).map_err(|_| EnvError::Parse {
        var: "SLURM_NTASKS_PER_NODE",
        value: v.to_string(),
        expected: "a task count like 4 or 4(x2)",
    })
}

/// Normalises `host[:port]` (IPv6 as `[::1]:port`) to `host:port`, filling
/// in [`DEFAULT_RDZV_PORT`].
pub fn parse_endpoint(var: &'static str, value: &str) -> Result<String, EnvError> {
    let bad = |why: &'static str| EnvError::Parse { var, value: value.to_string(), expected: why };
    let v = value.trim();
    let (host, port) = if let Some(rest) = v.strip_prefix('[') {
        let (h, after) = rest.split_once(']').ok_or_else(|| bad("host:port (IPv6 as [addr]:port)"))?;
        match after {
            "" => (format!("[{h}]"), None),
            p => (format!("[{h}]"), Some(p.strip_prefix(':').ok_or_else(|| bad("host:port (IPv6 as [addr]:port)"))?)),
        }
    } else {
        match v.rsplit_once(':') {
            Some((h, _)) if h.contains(':') => return Err(bad("host:port (IPv6 as [addr]:port)")),
            Some((h, p)) => (h.to_string(), Some(p)),
            None => (v.to_string(), None),
        }
    };
    if host.is_empty() || host.chars().any(char::is_whitespace) {
        return Err(bad("host:port"));
    }
    let port = match port {
        None => DEFAULT_RDZV_PORT,
        Some(p) => {
            p.parse::<u16>().ok().filter(|&p| p != 0).ok_or_else(|| bad("host:port with a port in 1..=65535"))?
        }
    };
    Ok(format!("{host}:{port}"))
}

impl LaunchEnv {
    /// Reads the launch layout from `vars` (see the module docs for the
    /// table and the precedence). Pure: no I/O.
    pub fn detect(vars: &HashMap<String, String>) -> Result<LaunchEnv, EnvError> {
        // --- our own, explicit variables -----------------------------------
        let nf_rank = num(vars, "NF_RANK")?;
        let nf_world = num(vars, "NF_WORLD_SIZE")?;
        let nf_local = num(vars, "NF_LOCAL_RANK")?;
        let nf_local_world = num(vars, "NF_LOCAL_WORLD_SIZE")?;
        let nf_node = num(vars, "NF_NODE_RANK")?;
        let nf_restarts = num(vars, "NF_RESTART_COUNT")?;
        let nf_endpoint = get(vars, "NF_RDZV_ENDPOINT").map(|v| parse_endpoint("NF_RDZV_ENDPOINT", v)).transpose()?;
        let token = get(vars, "NF_JOB_TOKEN").map(str::to_string);

        // --- torchrun / torchelastic and Kubeflow's PET_* ----------------------
        let t_rank = num(vars, "RANK")?;
        let t_world = num(vars, "WORLD_SIZE")?;
        let t_local = num(vars, "LOCAL_RANK")?;
        let t_local_world = num(vars, "LOCAL_WORLD_SIZE")?;
        let t_group = num(vars, "GROUP_RANK")?;
        let t_restarts = num(vars, "TORCHELASTIC_RESTART_COUNT")?;
        let pet_nnodes = pet_nnodes(vars)?;
        let pet_nproc =
            match get(vars, "PET_NPROC_PER_NODE") {
                Some(v) if v.parse::<usize>().is_err() => return Err(EnvError::Parse {
                    var: "PET_NPROC_PER_NODE",
                    value: v.to_string(),
                    expected:
                        "a process count (auto/gpu/cpu need torchrun to resolve them; set numProcPerNode to a number)",
                }),
                _ => num(vars, "PET_NPROC_PER_NODE")?,
            };
        let pet_node = num(vars, "PET_NODE_RANK")?;
        let torchrun_agent = get(vars, "TORCHELASTIC_RUN_ID").is_some();
        let torchrun = t_rank.is_some()
            || t_world.is_some()
            || t_group.is_some()
            || pet_nnodes.is_some()
            || pet_node.is_some()
            || pet_nproc.is_some();
        let master_addr = first([
            get(vars, "MASTER_ADDR").map(|v| ("MASTER_ADDR", v)),
            get(vars, "PET_MASTER_ADDR").map(|v| ("PET_MASTER_ADDR", v)),
        ]);
        let master_port = first([num(vars, "MASTER_PORT")?, num(vars, "PET_MASTER_PORT")?]);

        // --- Slurm ----------------------------------------------------------------
        let s_rank = num(vars, "SLURM_PROCID")?;
        let slurm = s_rank.is_some() || num(vars, "SLURM_NTASKS")?.is_some();
        let s_world = num(vars, "SLURM_NTASKS")?;
        let s_local = num(vars, "SLURM_LOCALID")?;
        let s_local_world = slurm_tasks_per_node(vars)?;
        let s_node = num(vars, "SLURM_NODEID")?;
        let s_restarts = num(vars, "SLURM_RESTART_COUNT")?;
        let s_nodelist = first([
            get(vars, "SLURM_JOB_NODELIST").map(|v| ("SLURM_JOB_NODELIST", v)),
            get(vars, "SLURM_NODELIST").map(|v| ("SLURM_NODELIST", v)),
        ]);

        // --- Kubernetes Indexed Job --------------------------------------------
        let k_index = num(vars, "JOB_COMPLETION_INDEX")?;

        // --- per field, highest precedence first ----------------------------------
        let local_rank = first([nf_local.clone(), t_local.clone(), s_local.clone()]);
        let local_world =
            first([nf_local_world.clone(), t_local_world.clone(), pet_nproc.clone(), s_local_world.clone()]);
        let node_rank = first([nf_node.clone(), t_group.clone(), pet_node.clone(), s_node.clone(), k_index.clone()]);

        let pet_rank = match (&pet_node, &pet_nproc) {
            (Some(node), Some(nproc)) => match (&t_local, nproc.value) {
                (Some(l), _) => Some(origin(
                    node.value * nproc.value + l.value,
                    format!("{}·{} + {}", node.from, nproc.from, l.from),
                )),
                (None, 1) => Some(origin(node.value, format!("{}·{}", node.from, nproc.from))),
                (None, _) => {
                    return Err(EnvError::Missing(format!(
                        "{} with {} needs LOCAL_RANK to tell the processes of a node apart",
                        node.from, nproc.from
                    )))
                }
            },
            _ => None,
        };
        let pet_world = match (&pet_nnodes, &pet_nproc) {
            (Some(n), Some(p)) => Some(origin(n.value * p.value, format!("{}·{}", n.from, p.from))),
            _ => None,
        };
        let k_rank = k_index.as_ref().map(|i| {
            let lw = local_world.as_ref().map_or(1, |o| o.value);
            let lr = local_rank.as_ref().map_or(0, |o| o.value);
            if lw == 1 {
                origin(i.value, i.from.clone())
            } else {
                origin(i.value * lw + lr, format!("{}·{lw} + {lr}", i.from))
            }
        });

        let rank_sources = [
            (Source::Coordinator, nf_rank),
            (Source::Torchrun, t_rank.or(pet_rank)),
            (Source::Slurm, s_rank),
            (Source::Kubernetes, k_rank),
        ];
        let (rank_source, rank) = match rank_sources.into_iter().find(|(_, r)| r.is_some()) {
            Some((s, r)) => (Some(s), r),
            None => (None, None),
        };
        let world = first([nf_world, t_world.or(pet_world), s_world]);

        // Derived endpoints: torchrun's master, Slurm's first host.
        let derived_endpoint = if torchrun {
            master_addr.map(|(var, addr)| -> Result<String, EnvError> {
                let port = match (&master_port, torchrun_agent) {
                    (Some(p), false) => p.value as u64,
                    _ => DEFAULT_RDZV_PORT as u64,
                };
                if port == 0 || port > u16::MAX as u64 {
                    return Err(EnvError::Parse {
                        var: "MASTER_PORT",
                        value: port.to_string(),
                        expected: "a port in 1..=65535",
                    });
                }
                parse_endpoint(var, &format!("{}:{port}", bracket_v6(addr)))
            })
        } else {
            None
        }
        .transpose()?;
        let derived_endpoint = match (derived_endpoint, slurm, s_nodelist) {
            (Some(e), _, _) => Some(e),
            (None, true, Some((var, list))) => {
                let hosts =
                    expand_hostlist(list).map_err(|why| EnvError::Hostlist { var, value: list.to_string(), why })?;
                Some(format!("{}:{DEFAULT_RDZV_PORT}", hosts[0]))
            }
            _ => None,
        };
        let rdzv_endpoint = match nf_endpoint {
            Some(e) => Some(e),
            None if world.as_ref().map(|w| w.value) != Some(1) => derived_endpoint,
            None => None,
        };

        let source = match rank_source {
            Some(s) => s,
            None if torchrun => Source::Torchrun,
            None if slurm => Source::Slurm,
            None if rdzv_endpoint.is_some() => Source::Coordinator,
            None => Source::Standalone,
        };

        let host = first([get(vars, "NF_HOST"), get(vars, "SLURMD_NODENAME"), get(vars, "HOSTNAME")])
            .unwrap_or("localhost")
            .to_string();
        let restart_count = first([nf_restarts, t_restarts, s_restarts]).map_or(0, |o| o.value);
        let restart_count = u32::try_from(restart_count).map_err(|_| EnvError::Parse {
            var: "NF_RESTART_COUNT",
            value: restart_count.to_string(),
            expected: "a restart count below 2^32",
        })?;

        // --- consistency ------------------------------------------------------------
        if let Some(w) = &world {
            if w.value == 0 {
                return Err(EnvError::Inconsistent(format!("{}: a job has at least one rank", w.from)));
            }
        }
        if let (Some(r), Some(w)) = (&rank, &world) {
            if r.value >= w.value {
                return Err(EnvError::Inconsistent(format!("{} but {}: ranks are 0..{}", r.from, w.from, w.value)));
            }
        }
        if let Some(lw) = &local_world {
            if lw.value == 0 {
                return Err(EnvError::Inconsistent(format!("{}: a host runs at least one process", lw.from)));
            }
        }
        if let (Some(l), Some(lw)) = (&local_rank, &local_world) {
            if l.value >= lw.value {
                return Err(EnvError::Inconsistent(format!(
                    "{} but {}: local ranks are 0..{}",
                    l.from, lw.from, lw.value
                )));
            }
        }
        if let (Some(lw), Some(w)) = (&local_world, &world) {
            if lw.value > w.value {
                return Err(EnvError::Inconsistent(format!(
                    "{} but {}: a host cannot run more ranks than the job has",
                    lw.from, w.from
                )));
            }
        }
        let distributed =
            world.as_ref().map_or(rank.as_ref().is_some_and(|r| r.value > 0) || k_index.is_some(), |w| w.value > 1);
        if distributed && rdzv_endpoint.is_none() {
            let what =
                rank.as_ref().map(|r| r.from.clone()).or(world.as_ref().map(|w| w.from.clone())).unwrap_or_default();
            return Err(EnvError::Missing(format!(
                "{what} makes this one rank of a distributed job, but there is no rendezvous endpoint: \
                 set NF_RDZV_ENDPOINT=host:{DEFAULT_RDZV_PORT} (where `coordinator serve` listens)"
            )));
        }
        if let (Some(e), None) = (&rdzv_endpoint, &token) {
            return Err(EnvError::Missing(format!(
                "this worker joins the coordinator at {e} but NF_JOB_TOKEN is not set: \
                 export the token `coordinator serve` printed (or pass --token to it)"
            )));
        }

        Ok(LaunchEnv {
            source,
            rank: rank.map(|o| o.value),
            world: world.map(|o| o.value),
            local_rank: local_rank.map_or(0, |o| o.value),
            local_world: local_world.map_or(1, |o| o.value),
            node_rank: node_rank.map(|o| o.value),
            host,
            rdzv_endpoint,
            job_token: token,
            restart_count,
        })
    }

    /// [`detect`](Self::detect) on this process's environment, with
    /// `HOSTNAME` filled from the kernel when the shell did not export it.
    pub fn from_process() -> Result<LaunchEnv, EnvError> {
        let mut vars: HashMap<String, String> = std::env::vars().collect();
        if !vars.contains_key("HOSTNAME") {
            if let Some(h) = local_hostname() {
                vars.insert("HOSTNAME".into(), h);
            }
        }
        Self::detect(&vars)
    }

    /// Whether this process must join a coordinator (else it runs alone).
    pub fn needs_rendezvous(&self) -> bool {
        self.rdzv_endpoint.is_some()
    }
}

/// This machine's host name from the kernel (`/proc/sys/kernel/hostname`).
pub fn local_hostname() -> Option<String> {
    std::fs::read_to_string("/proc/sys/kernel/hostname").ok().map(|s| s.trim().to_string()).filter(|s| !s.is_empty())
}

/// `::1` → `[::1]`, so it can take a `:port`.
pub fn bracket_v6(addr: &str) -> String {
    if addr.contains(':') && !addr.starts_with('[') {
        format!("[{addr}]")
    } else {
        addr.to_string()
    }
}

/// Expands a Slurm hostlist (`node[01-04,07],gpu2`, `rack[1-2]-n[1-2]`) in
/// Slurm's order. Ranges keep the zero padding of their lower bound.
/// The error says what is wrong and where.
pub fn expand_hostlist(list: &str) -> Result<Vec<String>, String> {
    let mut hosts = Vec::new();
    for item in split_top_level(list)? {
        if item.is_empty() {
            return Err("empty host name between commas".into());
        }
        // An item is literal text and bracket groups; expand the cartesian product.
        let mut partial: Vec<String> = vec![String::new()];
        let mut rest = item;
        while !rest.is_empty() {
            match rest.find('[') {
                None => {
                    if rest.contains(']') {
                        return Err(format!("unmatched ']' in {item:?}"));
                    }
                    partial.iter_mut().for_each(|p| p.push_str(rest));
                    rest = "";
                }
                Some(open) => {
                    let literal = &rest[..open];
                    if literal.contains(']') {
                        return Err(format!("unmatched ']' in {item:?}"));
                    }
                    let close =
                        rest[open..].find(']').map(|c| open + c).ok_or_else(|| format!("unclosed '[' in {item:?}"))?;
                    let group = &rest[open + 1..close];
                    if group.contains('[') {
                        return Err(format!("nested '[' in {item:?}"));
                    }
                    let values = expand_ranges(group)?;
                    if partial.len().saturating_mul(values.len()).saturating_add(hosts.len()) > MAX_HOSTLIST_HOSTS {
                        return Err(format!("expands to more than {MAX_HOSTLIST_HOSTS} hosts"));
                    }
                    partial =
                        partial.iter().flat_map(|p| values.iter().map(move |v| format!("{p}{literal}{v}"))).collect();
                    rest = &rest[close + 1..];
                }
            }
        }
        hosts.extend(partial);
        if hosts.len() > MAX_HOSTLIST_HOSTS {
            return Err(format!("expands to more than {MAX_HOSTLIST_HOSTS} hosts"));
        }
    }
    if hosts.is_empty() {
        return Err("no hosts".into());
    }
    Ok(hosts)
}

/// Splits on commas outside brackets.
fn split_top_level(list: &str) -> Result<Vec<&str>, String> {
    let (mut depth, mut start, mut items) = (0i32, 0usize, Vec::new());
    for (i, c) in list.char_indices() {
        match c {
            '[' => depth += 1,
            ']' => depth -= 1,
            ',' if depth == 0 => {
                items.push(list[start..i].trim());
                start = i + 1;
            }
            c if c.is_whitespace() => return Err(format!("whitespace at byte {i}")),
            _ => {}
        }
        if depth < 0 {
            return Err(format!("unmatched ']' at byte {i}"));
        }
    }
    if depth != 0 {
        return Err("unclosed '['".into());
    }
    items.push(list[start..].trim());
    Ok(items)
}

/// `01-04,07` → `01 02 03 04 07`.
fn expand_ranges(group: &str) -> Result<Vec<String>, String> {
    let mut out = Vec::new();
    for part in group.split(',') {
        let (lo, hi) = part.split_once('-').unwrap_or((part, part));
        let digits = |s: &str| !s.is_empty() && s.len() <= 18 && s.bytes().all(|b| b.is_ascii_digit());
        if !digits(lo) || !digits(hi) {
            return Err(format!("range {part:?} is not N or N-M"));
        }
        let (a, b): (u64, u64) = (lo.parse().unwrap(), hi.parse().unwrap());
        if b < a {
            return Err(format!("range {part:?} runs backwards"));
        }
        if (b - a) as usize >= MAX_HOSTLIST_HOSTS || out.len() + (b - a) as usize >= MAX_HOSTLIST_HOSTS {
            return Err(format!("expands to more than {MAX_HOSTLIST_HOSTS} hosts"));
        }
        let width = lo.len();
        out.extend((a..=b).map(|n| format!("{n:0width$}")));
    }
    Ok(out)
}

#[cfg(test)]
#[path = "env_tests.rs"]
mod tests;
