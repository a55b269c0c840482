//! Helpers for tests that run the real binaries as separate processes.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The `apex` binary next to this test executable (`target/<profile>/apex`).
pub fn apex_bin() -> PathBuf {
    bin("apex")
}

/// The workspace binary `name` next to this test executable (`target/<profile>/<name>`).
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let profile_dir = exe
        .parent()
        .and_then(|deps| deps.parent())
        .expect("test executable lives in target/<profile>/deps");
    let bin = profile_dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.exists(),
        "{} is missing: run `cargo build --release --bins` before the tests",
        bin.display()
    );
    assert_fresh(&bin);
    bin
}

/// Panics when a source file `bin` was built from changed after it was built (by the list
/// of sources cargo wrote beside it, `bin.d`): the tests would run another tree's binary.
fn assert_fresh(bin: &Path) {
    // Once per binary and test process: every `apex(…)` call asks again.
    static CHECKED: std::sync::Mutex<Vec<PathBuf>> = std::sync::Mutex::new(Vec::new());
    let mut checked = CHECKED.lock().unwrap_or_else(|p| p.into_inner());
    if checked.iter().any(|b| b == bin) {
        return;
    }
    checked.push(bin.to_path_buf());
    let built = std::fs::metadata(bin).and_then(|m| m.modified());
    let deps = std::fs::read_to_string(bin.with_extension("d"));
    let (Ok(built), Ok(deps)) = (built, deps) else {
        return;
    };
    // `bin: src1 src2 …`, spaces in paths escaped with a backslash.
    let list = deps
        .split_once(": ")
        .map_or("", |(_, l)| l)
        .replace("\\ ", "\u{0}");
    let sources: Vec<PathBuf> = list
        .split_whitespace()
        .map(|p| PathBuf::from(p.replace('\u{0}', " ")))
        .collect();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .and_then(|r| r.canonicalize().ok());
    assert!(
        root.is_none_or(|root| sources.iter().any(|s| s.starts_with(&root))),
        "{} was built from another checkout than this one: run `cargo build --release --bins` here",
        bin.display()
    );
    for src in sources {
        let changed = std::fs::metadata(&src).and_then(|m| m.modified());
        if let Ok(changed) = changed {
            assert!(
                changed <= built,
                "{} is older than its source {}: run `cargo build --release --bins` (scripts/test does) so the tests run this tree's binaries",
                bin.display(),
                src.display()
            );
        }
    }
}

/// Runs `apex args…` to completion, killing it after `limit`.
pub fn apex(args: &[&str], limit: Duration) -> Output {
    run_bin("apex", args, limit)
}

/// Runs the workspace binary `name` with `args` (`RUST_LOG=warn`) to its end, at most `limit`.
pub fn run_bin(name: &str, args: &[&str], limit: Duration) -> Output {
    let mut child = Command::new(bin(name))
        .args(args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {name}: {e}"));
    let deadline = Instant::now() + limit;
    loop {
        match child.try_wait().expect("wait for the child") {
            Some(_) => return child.wait_with_output().expect("collect its output"),
            None if Instant::now() > deadline => {
                let _ = child.kill();
                let out = child.wait_with_output().expect("collect its output");
                panic!(
                    "{name} {args:?} ran past {limit:?}; stderr:\n{}",
                    String::from_utf8_lossy(&out.stderr)
                );
            }
            None => std::thread::sleep(Duration::from_millis(50)),
        }
    }
}

pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// A finished single-process `apex train --no-apex --steps N` run (default preset) in a fresh
/// temporary directory; the run directory is `<tempdir>/run`.
pub fn short_run(steps: usize) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().expect("temporary directory");
    let run = dir.path().join("run");
    let steps = steps.to_string();
    let args = [
        "train",
        "--no-apex",
        "--steps",
        &steps,
        "--run-dir",
        run.to_str().expect("utf-8 path"),
        "--quiet",
    ];
    let out = apex(&args, Duration::from_secs(300));
    assert!(out.status.success(), "apex {args:?}: {}", text(&out.stderr));
    (dir, run)
}

/// A child process that is killed (and reaped) when dropped, so a failing test leaves no
/// server behind.
pub struct Child(pub std::process::Child);

impl Child {
    pub fn spawn(cmd: &mut Command) -> Self {
        Self(cmd.spawn().expect("spawn"))
    }

    /// Sends SIGTERM and waits up to `limit` for the exit status.
    pub fn terminate(&mut self, limit: Duration) -> Option<std::process::ExitStatus> {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let deadline = Instant::now() + limit;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.0.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }
}

impl Drop for Child {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Polls `f` every 20 ms until it returns `Some`, or panics with `what` after `limit`.
pub fn wait_for<T>(what: &str, limit: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let deadline = Instant::now() + limit;
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            Instant::now() < deadline,
            "timed out after {limit:?} waiting for {what}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A unique run id for a test, so parallel tests never share services.
pub fn test_run_id(tag: &str) -> String {
    use std::sync::atomic::{AtomicU32, Ordering};
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "test-{}-{tag}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// Pids of the processes whose command line holds `args` as consecutive words.
pub fn pids_with_args(args: &[&str]) -> Vec<u32> {
    let Ok(entries) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter_map(|e| e.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            let Ok(raw) = std::fs::read(format!("/proc/{pid}/cmdline")) else {
                return false;
            };
            let words: Vec<&[u8]> = raw.split(|&b| b == 0).collect();
            words
                .windows(args.len())
                .any(|w| w.iter().zip(args).all(|(w, a)| *w == a.as_bytes()))
        })
        .collect()
}

/// The pid of the run's process whose binary is `bin` (`apex-replay`, …): the one whose
/// command line holds `--run-dir run`.
pub fn pid_of(run: &str, bin: &str) -> Option<u32> {
    pids_with_args(&["--run-dir", run]).into_iter().find(|p| {
        std::fs::read(format!("/proc/{p}/cmdline")).is_ok_and(|c| {
            let exe = c.split(|&b| b == 0).next().unwrap_or_default();
            String::from_utf8_lossy(exe).ends_with(bin)
        })
    })
}

/// Sends `sig` (`-9`, `-STOP`, …) to `pid`, which must exist.
pub fn signal(pid: u32, sig: &str) {
    let sent = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .expect("kill runs");
    assert!(sent.success(), "kill {sig} {pid}");
}

/// The JSON file `name` of a run directory.
pub fn read_json(run: &std::path::Path, name: &str) -> serde_json::Value {
    let path = run.join(name);
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The tests' Python (`scripts/setup-mujoco --venv`): gymnasium, mujoco, the `mcap` reader,
/// iceoryx2 for `apexrl`.
pub fn python() -> String {
    let home = std::env::var("APEX_MUJOCO_HOME").unwrap_or("/var/tmp/apex-mujoco".into());
    format!("{home}/venv/bin/python")
}

/// `python` with the repository's `apexrl` package (`python/`) importable, as `pip install
/// ./python` makes it.
pub fn python_with_apexrl() -> Command {
    let mut c = Command::new(python());
    c.env(
        "PYTHONPATH",
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../python"),
    );
    c
}

/// A TCP port of loopback that was free a moment ago (bound, then released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// The hosts of a multi-host test: a learner's network namespace and one per actor host, each
/// actor host joined to the learner's by a veth pair (`10.77.<i>.1` on the learner's side,
/// `10.77.<i>.2` on the actor's). Every address lives inside these namespaces; dropping the
/// value removes them (and their links), also when the test fails.
pub struct Hosts {
    pub learner: String,
    pub actors: Vec<String>,
}

impl Hosts {
    pub fn new(tag: &str, actors: usize) -> Self {
        let base = format!("apex-{}-{tag}", std::process::id());
        let hosts = Self {
            learner: format!("{base}-L"),
            actors: (1..=actors).map(|i| format!("{base}-A{i}")).collect(),
        };
        let ip = |args: &[&str]| {
            let out = Command::new("ip").args(args).output().expect("run ip");
            assert!(
                out.status.success(),
                "ip {args:?}: {} (multi-host tests need root and iproute2)",
                text(&out.stderr)
            );
        };
        for ns in std::iter::once(&hosts.learner).chain(&hosts.actors) {
            ip(&["netns", "add", ns]);
            ip(&["-n", ns, "link", "set", "lo", "up"]);
        }
        for (i, ns) in hosts.actors.iter().enumerate() {
            let (i, l) = (i + 1, &hosts.learner);
            let here = format!("vA{i}");
            ip(&[
                "link", "add", &here, "netns", l, "type", "veth", "peer", "name", "vL", "netns", ns,
            ]);
            ip(&[
                "-n",
                l,
                "addr",
                "add",
                &format!("10.77.{i}.1/24"),
                "dev",
                &here,
            ]);
            ip(&[
                "-n",
                ns,
                "addr",
                "add",
                &format!("10.77.{i}.2/24"),
                "dev",
                "vL",
            ]);
            ip(&["-n", l, "link", "set", &here, "up"]);
            ip(&["-n", ns, "link", "set", "vL", "up"]);
        }
        hosts
    }

    /// `program` run inside namespace `ns`.
    pub fn command(ns: &str, program: &Path) -> Command {
        let mut c = Command::new("ip");
        c.args(["netns", "exec", ns]).arg(program);
        c
    }

    /// The learner's address as actor host `i` (1-based) reaches it.
    pub fn learner_addr(i: usize) -> String {
        format!("10.77.{i}.1")
    }

    /// Takes actor host `i`'s link down or up (on the learner's side).
    pub fn set_link(&self, i: usize, up: bool) {
        let state = if up { "up" } else { "down" };
        let ok = Command::new("ip")
            .args(["-n", &self.learner, "link", "set", &format!("vA{i}"), state])
            .status()
            .expect("run ip");
        assert!(ok.success(), "link vA{i} {state}");
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for ns in std::iter::once(&self.learner).chain(&self.actors) {
            let _ = Command::new("ip").args(["netns", "del", ns]).status();
        }
    }
}

/// An actor's hello, encoded for run `run` (its hash): actor `id`, pid 1, stream 1, the given
/// env spec hash (0: asks what the run is), no networks.
pub fn actor_hello(run: u64, id: u32, spec_hash: u64) -> Vec<u8> {
    let mut buf = Vec::new();
    apex_proto::wire::Hello {
        role: apex_proto::wire::Role::Actor,
        id,
        pid: 1,
        spec_hash,
        net_hash: 0,
        stream: 1,
        spec_json: String::new(),
        host: "test-host".into(),
    }
    .encode(run, &mut buf);
    buf
}

/// An `apex-replay` for Pendulum-v1 on its own in `dir` (run id `id`; a capacity of 1000 and
/// no warm-up: no learner samples it), with `extra` appended to its `config.toml`; returns it and its metrics address.
pub fn start_replay(dir: &Path, id: &str, extra: &str) -> (Child, std::net::SocketAddr) {
    pendulum_replay_files(dir, 1000, extra);
    spawn_replay(dir, id)
}

/// The run files an `apex-replay` of Pendulum-v1 reads in `dir`: its spec, and a config of
/// `capacity` with no warm-up (no learner samples it) and `extra` appended. Returns the spec.
pub fn pendulum_replay_files(dir: &Path, capacity: usize, extra: &str) -> apex_proto::RunSpec {
    let spec = apex_envs::make("Pendulum-v1")
        .expect("Pendulum-v1")
        .spec()
        .clone();
    let json = serde_json::to_string(&spec).expect("a spec serialises");
    std::fs::write(dir.join("spec.json"), json).expect("write spec.json");
    let config = format!(
        "seed = 1\n[prioritized]\ncapacity = {capacity}\n[rate_limiter]\nmin_size = 1\nhold_warm_up = false\n{extra}"
    );
    std::fs::write(dir.join("config.toml"), config).expect("write config.toml");
    spec
}

/// An `apex-replay` of the run files in `dir` (run id `id`), its log in `dir/replay.log`;
/// returns it and its metrics address.
pub fn spawn_replay(dir: &Path, id: &str) -> (Child, std::net::SocketAddr) {
    let server = Child::spawn(
        Command::new(bin("apex-replay"))
            .arg("--run-dir")
            .arg(dir)
            .args(["--run-id", id])
            .env("RUST_LOG", "warn")
            .stderr(std::fs::File::create(dir.join("replay.log")).expect("replay.log")),
    );
    let addr = wait_for(
        "the replay's metrics endpoint",
        Duration::from_secs(20),
        || apex_process::endpoint(dir, "replay"),
    );
    (server, addr)
}
/// A tmpfs of `size` on a fresh directory, unmounted when dropped.
pub struct Tmpfs(tempfile::TempDir);

impl Tmpfs {
    pub fn mount(size: &str) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(dir.path())
            .status()
            .is_ok_and(|s| s.success());
        assert!(ok, "mounting a tmpfs needs root (CI runs as root)");
        Self(dir)
    }

    pub fn path(&self) -> &Path {
        self.0.path()
    }
}

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount")
            .arg(self.0.path())
            .status();
    }
}

/// Holds the filesystem of `path` full while it lives: a file there is written until the disk
/// refuses, then topped up every 2 ms, so that space a process of the run frees (a failed
/// checkpoint's partial copy, a replaced checkpoint's `.old`) is taken back before that
/// process's next write instead of letting it through. Dropping it (or [`DiskFull::release`])
/// removes the file: room returns.
pub struct DiskFull {
    path: PathBuf,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    topper: Option<std::thread::JoinHandle<u64>>,
}

impl DiskFull {
    pub fn hold(path: &Path) -> Self {
        use std::sync::atomic::{AtomicBool, Ordering};
        let mut file = std::fs::File::create(path).unwrap();
        top_up(&mut file);
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let topper = {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let mut taken_back = 0;
                while !stop.load(Ordering::Relaxed) {
                    taken_back += top_up(&mut file);
                    std::thread::sleep(Duration::from_millis(2));
                }
                taken_back
            })
        };
        Self {
            path: path.to_path_buf(),
            stop,
            topper: Some(topper),
        }
    }

    /// Ends the hold and removes the file. Returns the bytes it took back after the first
    /// fill: what the run's processes freed while the disk was held full.
    pub fn release(mut self) -> u64 {
        self.end()
    }

    fn end(&mut self) -> u64 {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let taken_back = self.topper.take().map_or(0, |t| t.join().unwrap_or(0));
        let _ = std::fs::remove_file(&self.path);
        taken_back
    }
}

impl Drop for DiskFull {
    fn drop(&mut self) {
        self.end();
    }
}

/// Appends to `file` until its disk refuses; returns the bytes written.
fn top_up(file: &mut std::fs::File) -> u64 {
    use std::io::Write;
    let chunk = [0u8; 1 << 16];
    let mut written = 0;
    while let Ok(n @ 1..) = file.write(&chunk) {
        written += n as u64;
    }
    // Where blocks are allocated at writeback, the refusal comes here.
    let _ = file.sync_all();
    written
}

/// The address process `pid` serves `/metrics` on, from its listening loopback sockets
/// (`/proc/<pid>/fd` and `/proc/net/tcp`): for a process that could not record it in the run
/// directory (a full disk).
pub fn metrics_of(pid: u32) -> Option<std::net::SocketAddr> {
    let sockets: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .ok()?
        .flatten()
        .filter_map(|fd| {
            let link = std::fs::read_link(fd.path()).ok()?;
            let inode = link.to_str()?.strip_prefix("socket:[")?.strip_suffix(']')?;
            Some(inode.to_string())
        })
        .collect();
    let tcp = std::fs::read_to_string("/proc/net/tcp").ok()?;
    // Columns: sl, local address (hex ip:port), remote, state (0A = listening), …, inode (9).
    tcp.lines()
        .skip(1)
        .filter_map(|line| {
            let cols: Vec<&str> = line.split_whitespace().collect();
            let (ip, port) = cols.get(1)?.split_once(':')?;
            let listening = cols.get(3) == Some(&"0A") && ip == "0100007F";
            let own = sockets.iter().any(|s| cols.get(9) == Some(&s.as_str()));
            let port = u16::from_str_radix(port, 16).ok()?;
            (listening && own).then(|| std::net::SocketAddr::from(([127, 0, 0, 1], port)))
        })
        .find(|&addr| {
            apex_telemetry::fetch(addr, "/metrics").is_ok_and(|p| p.starts_with("HTTP/1.1 200"))
        })
}

/// `apex train ARGS --quiet --config CONFIG` on a run directory in `fs`, with the config file
/// and stderr (`outside/stderr`) off the tmpfs so that only the run directory's disk fills up.
/// Returns once the first checkpoint is written, with the run directory and a path on `fs` for
/// [`DiskFull::hold`].
pub fn train_on_tmpfs(
    fs: &Tmpfs,
    outside: &Path,
    config: &str,
    args: &[&str],
) -> (Child, PathBuf, PathBuf) {
    let (run, filler) = (fs.path().join("run"), fs.path().join("filler"));
    let (cfg, log) = (outside.join("run.toml"), outside.join("stderr"));
    std::fs::write(&cfg, config).unwrap();
    let child = Child::spawn(
        Command::new(apex_bin())
            .arg("train")
            .args(args)
            .arg("--quiet")
            .arg("--config")
            .arg(&cfg)
            .arg("--run-dir")
            .arg(&run)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log).unwrap()),
    );
    wait_for("the first checkpoint", Duration::from_secs(300), || {
        run.join("checkpoint/state.json").exists().then_some(())
    });
    (child, run, filler)
}

/// Rows per batch, an actor's window and its spool while the link is silent, as the replay
/// kill tests set them: an actor pauses its envs after `SPOOL` spooled batches instead of collecting
/// ~65k transitions with the old policy while the replay restarts.
pub const ROWS: u64 = 64;
pub const WINDOW: u64 = 64;
pub const SPOOL: u64 = 8;
/// How often the kill tests' replays write their segments.
pub const FLUSH_EVERY_S: f64 = 0.5;

pub fn kill_test_config() -> String {
    format!(
        "[persistence]\nflush_every_s = {FLUSH_EVERY_S}\n\
         [actors]\nflush_rows = {ROWS}\nspool_batches = {SPOOL}\n\
         [transport]\ntransition_queue = {WINDOW}\n"
    )
}

/// Every row the actors collected (their `actor-N.json` files, at `actors`) is in the replay
/// once, still held by its actor at the end (no more than its window and spool), or in a batch
/// the dead replay acknowledged but had not written (counted as lost at the restart).
pub fn check_accounts(stats: &serde_json::Value, actors: &[PathBuf]) {
    let (mut collected, mut unacknowledged) = (0, 0);
    for file in actors {
        let own = read_json(
            file.parent().unwrap(),
            &file.file_name().unwrap().to_string_lossy(),
        );
        let holds = own["unacknowledged"].as_u64().unwrap();
        assert!(
            holds <= (WINDOW + SPOOL + 1) * ROWS,
            "{}: {own}",
            file.display()
        );
        collected += own["transitions_collected"].as_u64().unwrap();
        unacknowledged += holds;
    }
    let restored = stats["recovery"]["rows_restored"].as_u64().unwrap();
    let received = stats["transitions_received"].as_u64().unwrap();
    let lost = stats["lost_at_restart"].as_u64().unwrap() * ROWS;
    let held = restored + received;
    eprintln!(
        "actors collected {collected}; the replay holds {held} ({restored} restored, \
         {received} after the restart), lost at the restart {lost}, unacknowledged {unacknowledged}"
    );
    assert_eq!(stats["size"].as_u64().unwrap(), held, "{stats}");
    assert!(held <= collected, "{held} rows from {collected}: {stats}");
    assert!(held + unacknowledged + lost >= collected, "{stats}");
}

/// `apex certs init` and `apex certs issue` in `dir`, through the command; `learner` (the
/// replay's host here) gets the router's certificate.
pub fn certs(dir: &Path, names: &[&str]) {
    let d = dir.to_str().expect("a UTF-8 path");
    let out = apex(&["certs", "init", "--dir", d], Duration::from_secs(30));
    assert!(out.status.success(), "{}", text(&out.stderr));
    for name in names {
        let router = (*name == "learner").then_some("--router");
        let args = ["certs", "issue", name, "--dir", d];
        let out = apex(
            &[&args[..], router.as_slice()].concat(),
            Duration::from_secs(30),
        );
        assert!(out.status.success(), "{}", text(&out.stderr));
    }
}

/// The TLS files of `name` in the certificate directory `dir`.
pub fn tls_files(dir: &Path, name: &str) -> apex_transport::TlsFiles {
    apex_transport::TlsFiles {
        ca: dir.join("ca.pem"),
        cert: dir.join(format!("{name}.pem")),
        key: dir.join(format!("{name}.key")),
    }
}

/// A memory cgroup of its own under this process's (v1 or v2), limited to `limit` bytes,
/// removed when dropped (after the processes put in it have ended).
pub struct MemoryCgroup {
    dir: PathBuf,
}

impl MemoryCgroup {
    pub fn new(tag: &str, limit: u64) -> Self {
        let own = apex_replay::memory::MemoryCgroup::own()
            .expect("a memory cgroup (v1 or v2) in /proc/self/cgroup");
        let dir = own
            .dir
            .join(format!("apex-test-{tag}-{}", std::process::id()));
        std::fs::create_dir(&dir).unwrap_or_else(|e| {
            panic!(
                "creating the memory cgroup {} (needs root): {e}",
                dir.display()
            )
        });
        let cgroup = Self { dir };
        std::fs::write(cgroup.dir.join(own.limit), limit.to_string())
            .unwrap_or_else(|e| panic!("limiting {}: {e}", cgroup.dir.display()));
        cgroup
    }

    /// `program` started inside the cgroup: a shell puts itself in, then becomes `program`
    /// (after `fork`, a multi-threaded test process may not allocate to write the pid itself).
    pub fn command(&self, program: &Path) -> Command {
        let mut cmd = Command::new("sh");
        cmd.arg("-c")
            .arg(r#"echo $$ > "$0/cgroup.procs" && exec "$@""#)
            .arg(&self.dir)
            .arg(program);
        cmd
    }
}

impl Drop for MemoryCgroup {
    fn drop(&mut self) {
        // A cgroup goes only once empty; its processes are reaped by now, but the kernel may
        // take a moment to see them gone.
        for _ in 0..100 {
            if std::fs::remove_dir(&self.dir).is_ok() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}
