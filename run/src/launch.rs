//! `apex train` in the distributed (Ape-X) mode, on one host: starts the replay server, the
//! learner and N actor processes (the sibling binaries `apex-replay`, `apex-learner`,
//! `apex-actor`), supervises them and shuts them down.
//!
//! - A crashed actor is restarted (with a new seed) and picks up the newest weights.
//! - Ctrl-C (SIGINT/SIGTERM) stops the learner first, which writes its final checkpoint, then
//!   the actors and the replay; every process removes its shared-memory files on the way out.
//! - Each process logs to `<run-dir>/logs/<role>.log` and serves Prometheus metrics on a free
//!   port recorded in `<run-dir>/endpoints/<role>.metrics`.

use crate::TrainConfig;
use crate::restarts::{self, Crashes};
use crate::run_dir::{self, RunError, io};
use apex_learner::learner::EXIT_FINAL_CHECKPOINT;
use apex_learner::{Restarts, TrainSummary};
use apex_process as process;
use apex_proto::wire::{ActorChange, ActorEvent, Progress, hostname};
use apex_proto::{RunId, Service};
use apex_transport::Link;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// How long a process gets to exit after SIGTERM before it is killed.
const GRACE: Duration = Duration::from_secs(30);
/// The exit of one actor within [`restarts::WINDOW`] that ends the run (its 100th).
const MAX_RESTARTS: usize = 100;
/// The exit of the replay or the learner within the window that ends the run: sooner, as one
/// that cannot start (a bad file, a full disk) fails the same way each time.
const MAX_CORE_RESTARTS: usize = 10;

struct Proc {
    role: String,
    child: Child,
}

type Result<T> = std::result::Result<T, RunError>;

/// The workspace binary `name` installed next to this one.
pub fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().map_err(io(Path::new("the apex binary")))?;
    let path = exe.with_file_name(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    if !path.exists() {
        return Err(RunError::Process {
            what: format!(
                "{} is missing: the distributed mode needs apex-replay, apex-learner and apex-actor next to apex (cargo build --release --bins), or use --no-apex",
                path.display()
            ),
            log: String::new(),
        });
    }
    Ok(path)
}

/// Has the kernel SIGTERM `cmd`'s process when the thread that spawns it dies, so a killed
/// launcher (or bench) never leaves a run behind; it holds through `ip netns exec`.
pub fn dies_with_parent(cmd: &mut Command) -> &mut Command {
    // SAFETY: prctl is async-signal-safe, and this closure touches nothing else.
    #[cfg(target_os = "linux")]
    unsafe {
        use std::os::unix::process::CommandExt;
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    cmd
}

pub fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on our own child's pid; a stale pid only yields ESRCH.
    unsafe {
        libc::kill(child.id() as libc::pid_t, sig);
    }
}

fn log_tail(run_dir: &Path, role: &str) -> String {
    let text = std::fs::read_to_string(run_dir.join("logs").join(format!("{role}.log")))
        .unwrap_or_default();
    // Under RUST_BACKTRACE an error ends in its stack; the message above it names the problem.
    let text = text
        .rsplit_once("\nStack backtrace:")
        .map_or(text.as_str(), |(message, _)| message);
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(15)..].join("\n")
}

/// The learner's arguments and how it starts: from the run's newest checkpoint, or afresh
/// when there is none yet (a new run, or one killed before its first).
fn learner_start(run_dir: &Path) -> (Vec<String>, &'static str) {
    match apex_learner::checkpoint::find(run_dir) {
        Some(_) => (vec!["--resume".to_string()], "from its newest checkpoint"),
        None => (vec![], "from scratch (no checkpoint yet)"),
    }
}

/// Whether the learner trained to its end but could not write its final checkpoint.
fn final_checkpoint_failed(status: ExitStatus) -> bool {
    status.code() == Some(EXIT_FINAL_CHECKPOINT.into())
}

/// The error of a process that failed, with the end of its log.
fn failed(run_dir: &Path, role: &str, what: String) -> RunError {
    RunError::Process {
        what,
        log: log_tail(run_dir, role),
    }
}

struct Launcher {
    run_dir: PathBuf,
    run_id: RunId,
    procs: Vec<Proc>,
}

impl Launcher {
    /// `role` exited (`status`): its restart comes after a back-off (the loop goes on
    /// meanwhile), or its crashes end the run.
    fn crashed(
        &mut self,
        role: &str,
        status: ExitStatus,
        crashes: &mut Crashes,
        how: &str,
    ) -> Result<()> {
        self.procs.retain(|p| p.role != role);
        match crashes.exited(Instant::now()) {
            Ok(wait) => {
                let wait_s = format!("{:.1}", wait.as_secs_f64());
                let restart = crashes.total + 1;
                tracing::warn!(%role, %status, restart, wait_s, "{role} exited: restarting it {how}");
                Ok(())
            }
            Err(n) => {
                let within = restarts::WINDOW.as_secs() / 60;
                let what =
                    format!("{role} exited {n} times within {within} minutes (last: {status})");
                Err(failed(&self.run_dir, role, what))
            }
        }
    }

    fn spawn(&mut self, bin: &str, role: &str, extra: &[String]) -> Result<()> {
        let logs = self.run_dir.join("logs");
        std::fs::create_dir_all(&logs).map_err(io(&logs))?;
        let path = logs.join(format!("{role}.log"));
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        let log2 = log.try_clone().map_err(io(&path))?;
        let mut cmd = Command::new(sibling(bin)?);
        let child = dies_with_parent(&mut cmd)
            .arg("--run-dir")
            .arg(&self.run_dir)
            .args(["--run-id", self.run_id.as_str()])
            .args(extra)
            .stdin(Stdio::null())
            .stdout(log2)
            .stderr(log)
            .spawn()
            .map_err(io(Path::new(bin)))?;
        self.procs.push(Proc {
            role: role.to_string(),
            child,
        });
        Ok(())
    }

    fn find(&mut self, role: &str) -> Option<&mut Proc> {
        self.procs.iter_mut().find(|p| p.role == role)
    }

    /// SIGTERM to `roles` (in order, each awaited up to the grace period), then SIGKILL.
    fn stop(&mut self, roles: &[&str]) {
        for role in roles {
            for p in self.procs.iter_mut().filter(|p| p.role.starts_with(role)) {
                signal(&p.child, libc::SIGTERM);
            }
            let deadline = Instant::now() + GRACE;
            for p in self.procs.iter_mut().filter(|p| p.role.starts_with(role)) {
                while Instant::now() < deadline {
                    if let Ok(Some(_)) = p.child.try_wait() {
                        break;
                    }
                    std::thread::sleep(Duration::from_millis(20));
                }
                if let Ok(None) = p.child.try_wait() {
                    tracing::warn!(role = %p.role, "did not stop in time: killed");
                    let _ = p.child.kill();
                    let _ = p.child.wait();
                }
            }
        }
    }
}

impl Drop for Launcher {
    fn drop(&mut self) {
        for p in &mut self.procs {
            if let Ok(None) = p.child.try_wait() {
                let _ = p.child.kill();
                let _ = p.child.wait();
            }
        }
    }
}

/// One line of the run's output per actor event, saying where the actor runs.
fn report(e: &ActorEvent, here: &str) {
    let place = match e.host.as_str() {
        h if h == here => "this host".to_string(),
        h => format!("{h} (another host)"),
    };
    match e.change {
        ActorChange::Joined => {
            tracing::info!(actor = e.actor, pid = e.pid, "actor joined from {place}")
        }
        ActorChange::LinkDown => tracing::warn!(
            actor = e.actor,
            "actor on {place}: link down (no heartbeat); the run goes on without it"
        ),
        ActorChange::LinkBack => tracing::info!(actor = e.actor, "actor on {place}: link back"),
    }
}

fn exited(p: &mut Proc) -> Option<ExitStatus> {
    p.child.try_wait().ok().flatten()
}

/// Runs `cfg` in the distributed mode in `run_dir` (created; must not hold a checkpoint).
pub fn run(
    cfg: &TrainConfig,
    run_dir: &Path,
    on_status: impl FnMut(&Progress),
) -> Result<TrainSummary> {
    let mut cfg = cfg.clone();
    run_dir::create(&mut cfg, run_dir)?;
    let run_dir = run_dir.canonicalize().map_err(io(run_dir))?;
    supervise(&cfg, &run_dir, None, on_status)
}

/// Continues the distributed run in `run_dir` at `env_steps` (the config and count
/// [`run_dir::resumable`] read): the learner from its checkpoint, the replay from its segments.
pub fn resume(
    cfg: &TrainConfig,
    run_dir: &Path,
    env_steps: u64,
    on_status: impl FnMut(&Progress),
) -> Result<TrainSummary> {
    let run_dir = run_dir.canonicalize().map_err(io(run_dir))?;
    supervise(cfg, &run_dir, Some(env_steps), on_status)
}

/// The crashes of each role of a run.
struct RoleCrashes {
    learner: Crashes,
    replay: Crashes,
    actors: Vec<Crashes>,
}

impl RoleCrashes {
    fn new(actors: usize) -> Self {
        Self {
            learner: Crashes::new(MAX_CORE_RESTARTS),
            replay: Crashes::new(MAX_CORE_RESTARTS),
            actors: (0..actors).map(|_| Crashes::new(MAX_RESTARTS)).collect(),
        }
    }

    fn restarts(&self) -> Restarts {
        Restarts {
            replay: self.replay.total,
            learner: self.learner.total,
            actors: self.actors.iter().map(|c| c.total).sum(),
        }
    }
}

impl Launcher {
    /// Starts again each crashed process whose back-off has passed: the learner from its
    /// newest checkpoint (or afresh), the replay from its segments, an actor with its next seed.
    fn restart_due(
        &mut self,
        crashes: &mut RoleCrashes,
        actor_args: &dyn Fn(usize, u64) -> Vec<String>,
    ) -> Result<()> {
        let now = Instant::now();
        if crashes.learner.due(now) {
            let args = learner_start(&self.run_dir).0;
            self.spawn("apex-learner", "learner", &args)?;
        }
        if crashes.replay.due(now) {
            self.spawn("apex-replay", "replay", &["--resume".to_string()])?;
        }
        for (i, c) in crashes.actors.iter_mut().enumerate() {
            if c.due(now) {
                self.spawn("apex-actor", &format!("actor-{i}"), &actor_args(i, c.total))?;
            }
        }
        Ok(())
    }

    /// Shows what the actors and the learner said since the last look.
    fn drain_events(
        &self,
        actors: &apex_transport::Receiver,
        progress: &apex_transport::Receiver,
        here: &str,
        on_status: &mut impl FnMut(&Progress),
    ) {
        let hash = self.run_id.hash();
        let drained = actors.drain(|b| match ActorEvent::decode(b, hash) {
            Ok(e) => report(&e, here),
            Err(e) => tracing::debug!(error = %e, "actor event refused"),
        });
        if let Err(e) = drained {
            tracing::debug!(error = %e, "actor events receive failed");
        }
        let mut newest = None;
        if let Err(e) = progress.drain(|b| newest = Progress::decode(b, hash).ok()) {
            tracing::debug!(error = %e, "progress receive failed");
        }
        if let Some(p) = newest {
            on_status(&p);
        }
    }
}

/// What the env's spec, brought by the first actor, decides for the learner (the dims OFENet
/// predicts): into the run's `config.toml` before the learner reads it.
fn take_env_defaults(cfg: &TrainConfig, run_dir: &Path) -> Result<()> {
    let spec = apex_proto::run_dir::RunDir::open(run_dir)?.spec;
    let mut with = cfg.clone();
    with.apply_env_defaults(spec.aux_target_dims);
    if with != *cfg {
        tracing::info!(target_dims = ?with.learner.ofenet.target_dims, "OFENet predicts the observation dims the env's spec names");
        run_dir::write_config(&with, run_dir)?;
    }
    Ok(())
}

/// Starts and watches the processes of a run whose directory is ready. `resumed_at`: the env
/// steps a resumed run has (its processes continue from their files; actor seeds move on).
fn supervise(
    cfg: &TrainConfig,
    run_dir: &Path,
    resumed_at: Option<u64>,
    on_status: impl FnMut(&Progress),
) -> Result<TrainSummary> {
    let stop = process::stop_flag().map_err(io(Path::new("signal handlers")))?;
    let mut l = Launcher::new(cfg, run_dir)?;
    l.start_replay(cfg, resumed_at.is_some(), &stop)?;
    // A resumed run's actors must not replay the first session's seeds.
    let first_incarnation = resumed_at.unwrap_or(0);
    let actor_args = |i: usize, restarts: u64| {
        vec![
            "--actor-id".to_string(),
            i.to_string(),
            "--incarnation".to_string(),
            (first_incarnation + restarts).to_string(),
        ]
    };
    l.start_learner_and_actors(cfg, &actor_args)?;
    let mut crashes = RoleCrashes::new(cfg.actors.count);
    let outcome = l.watch(cfg, &mut crashes, &stop, &actor_args, on_status);
    l.finish(outcome?, &crashes)
}

impl Launcher {
    /// The launcher of the run in `run_dir`, under its id: the configured one, else the
    /// directory's name plus this process' pid (unique on this host, readable in iceoryx2's
    /// tools), written to `run-id` for remote actors.
    fn new(cfg: &TrainConfig, run_dir: &Path) -> Result<Self> {
        let run_dir = run_dir.to_path_buf();
        let _ = std::fs::remove_dir_all(run_dir.join("endpoints"));
        let _ = std::fs::remove_file(run_dir.join("summary.json"));
        let base: String = RunId::of_dir(&run_dir).as_str().chars().take(48).collect();
        let id = match &cfg.transport.run_id {
            Some(id) => id.clone(),
            None => format!("{base}-{}", std::process::id()),
        };
        let run_id = RunId::new(&id).map_err(|e| RunError::Process {
            what: e.to_string(),
            log: String::new(),
        })?;
        let id_file = run_dir.join("run-id");
        std::fs::write(&id_file, format!("{}\n", run_id.as_str())).map_err(io(&id_file))?;
        Ok(Self {
            run_dir,
            run_id,
            procs: Vec::new(),
        })
    }

    /// Starts the replay (`resume`: from its segments) and waits until it serves. A run whose
    /// env is served on other hosts only has its replay come up once the first actor has
    /// brought the env's spec, however long that takes; what the spec decides for the learner
    /// is then written into its config.
    fn start_replay(&mut self, cfg: &TrainConfig, resume: bool, stop: &AtomicBool) -> Result<()> {
        let args = if resume {
            vec!["--resume".to_string()]
        } else {
            vec![]
        };
        self.spawn("apex-replay", "replay", &args)?;
        let run_dir = self.run_dir.clone();
        let awaiting = !run_dir.join("spec.json").exists();
        if awaiting {
            tracing::info!(
                env = %cfg.learner.env_id,
                "waiting for the first actor to bring the env's spec: apex-actor --connect {} --run-id {} --env {}",
                cfg.transport.listen.join(" --connect "),
                self.run_id.as_str(),
                cfg.learner.env_id
            );
        }
        let started = Instant::now();
        while process::endpoint(&run_dir, "replay").is_none() {
            if let Some(status) = self.find("replay").and_then(exited) {
                let what = format!("the replay server exited ({status})");
                return Err(failed(&run_dir, "replay", what));
            }
            if stop.load(Ordering::Relaxed) {
                let what = "stopped before the run started".to_string();
                return Err(failed(&run_dir, "replay", what));
            }
            if !awaiting && started.elapsed() > Duration::from_secs(30) {
                let what = "the replay server did not come up".to_string();
                return Err(failed(&run_dir, "replay", what));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if awaiting {
            take_env_defaults(cfg, &run_dir)?;
        }
        Ok(())
    }

    /// Starts the learner (from the newest checkpoint, or afresh: a run killed before its
    /// first one resumes its replay only) and the local actors, and says where the run is.
    fn start_learner_and_actors(
        &mut self,
        cfg: &TrainConfig,
        actor_args: &dyn Fn(usize, u64) -> Vec<String>,
    ) -> Result<()> {
        self.spawn("apex-learner", "learner", &learner_start(&self.run_dir).0)?;
        for i in 0..cfg.actors.count {
            self.spawn("apex-actor", &format!("actor-{i}"), &actor_args(i, 0))?;
        }
        tracing::info!(
            run_dir = %self.run_dir.display(),
            run_id = self.run_id.as_str(),
            actors = cfg.actors.count,
            envs_per_actor = cfg.actors.envs_per_actor,
            "distributed run started (logs in <run-dir>/logs)"
        );
        if !cfg.transport.listen.is_empty() {
            if cfg.transport.insecure {
                tracing::warn!(
                    listen = ?cfg.transport.listen,
                    "plaintext endpoint beyond loopback (transport.insecure): anyone on that network can join this run"
                );
            }
            tracing::info!(
                "actors on other hosts: apex-actor --connect {} --run-id {}",
                cfg.transport.listen.join(" --connect "),
                self.run_id.as_str()
            );
        }
        Ok(())
    }

    /// Watches the processes until the learner is done (its exit status) or a stop (`None`):
    /// a crashed one starts again after its back-off, or its crashes end the run; what the
    /// actors and the learner say is shown meanwhile.
    fn watch(
        &mut self,
        cfg: &TrainConfig,
        crashes: &mut RoleCrashes,
        stop: &AtomicBool,
        actor_args: &dyn Fn(usize, u64) -> Vec<String>,
        mut on_status: impl FnMut(&Progress),
    ) -> Result<Option<ExitStatus>> {
        let run_dir = self.run_dir.clone();
        let link = Link::new(&self.run_id, &cfg.transport, "apex-launcher")?;
        let progress = link.receiver(Service::Progress)?;
        let actors = link.receiver(Service::Actors)?;
        let here = hostname();
        loop {
            if stop.load(Ordering::Relaxed) {
                tracing::info!("stopping: learner first, for its final checkpoint");
                return Ok(None);
            }
            if let Some(status) = self.find("learner").and_then(exited) {
                // Done (its steps or its time), or stopped: its final checkpoint is written.
                // Not restarted when it trained to its end but its final checkpoint failed: it
                // would train again into the same full disk.
                if status.success() || final_checkpoint_failed(status) {
                    return Ok(Some(status));
                }
                let how = learner_start(&run_dir).1;
                self.crashed("learner", status, &mut crashes.learner, how)?;
            }
            if let Some(status) = self.find("replay").and_then(exited) {
                // The learner and the actors wait for it meanwhile.
                self.crashed("replay", status, &mut crashes.replay, "from its segments")?;
            }
            for (i, c) in crashes.actors.iter_mut().enumerate() {
                let role = format!("actor-{i}");
                if let Some(status) = self.find(&role).and_then(exited) {
                    self.crashed(&role, status, c, "")?;
                }
            }
            self.restart_due(crashes, actor_args)?;
            self.drain_events(&actors, &progress, &here, &mut on_status);
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Stops what still runs (the learner first, for its final checkpoint, when the run was
    /// stopped), then completes the learner's `summary.json` with the restarts.
    fn finish(
        &mut self,
        outcome: Option<ExitStatus>,
        crashes: &RoleCrashes,
    ) -> Result<TrainSummary> {
        let run_dir = self.run_dir.clone();
        if outcome.is_none() {
            self.stop(&["learner"]);
        }
        self.stop(&["actor", "replay"]);
        let learner_status = outcome.or_else(|| self.find("learner").and_then(exited));
        if let Some(status) = learner_status
            && !status.success()
        {
            let what = match final_checkpoint_failed(status) {
                true => {
                    "the learner trained to its end but could not write its final checkpoint".into()
                }
                false => format!("the learner exited ({status})"),
            };
            return Err(failed(&run_dir, "learner", what));
        }
        let n = crashes.restarts();
        if n != Restarts::default() {
            tracing::info!(?n, "processes were restarted during the run");
        }
        let path = run_dir.join("summary.json");
        let text = std::fs::read_to_string(&path).map_err(io(&path))?;
        let mut summary: TrainSummary = serde_json::from_str(&text)
            .map_err(|e| failed(&run_dir, "learner", format!("{}: {e}", path.display())))?;
        summary.restarts = n;
        let json = serde_json::to_string_pretty(&summary).unwrap_or_default();
        apex_proto::write_atomic(&path, json).map_err(io(&path))?;
        Ok(summary)
    }
}
