//! Transport timings against the peers of `transport_replay_peers.py`:
//!
//! - `ingest`: K actor processes send batches of `--rows` transitions (the peers' layout:
//!   obs 17, act 6) to a real `apex-replay` process, which decodes, validates and inserts them
//!   into its 1M prioritized replay; the rate is what the replay took per second, from the
//!   first transition in to the last (its metrics are read at those two ends only). Each
//!   producer sends as an actor does, through an [`Outbox`] (its window of unacknowledged
//!   batches). Peers: `manager 1024 390` (tf2rl's Ape-X path), `queue 1024 781 copy`.
//!   The peers' rows (row i holds i) compress some 300× in the segments; `--rollouts` sends
//!   `--env`'s own transitions instead, for what persistence costs a run. Beside the rate, a
//!   line gives the segments' bytes per row they hold, the rows kept in memory only because the
//!   writer fell behind, and the writer thread's CPU time per row it wrote.
//! - `broadcast`: a policy's weights of about `--bytes` to K subscriber processes; the time from
//!   send until the last of them holds a decoded policy it can act with (each looks for new
//!   weights every 100 µs, as an actor does between steps). Peer: `qblob 20000000 20` (one
//!   receiver, which holds a copy of the bytes). Remote with `--relay`, the subscribers take
//!   them from their host's relay (`apex-actor --relay`'s code), which downloads each once.
//!
//! `--remote tcp|tls|quic`: the other side is on another host, over zenoh, through an
//! `apex-replay` (the run's router) listening on `--host` (loopback unless given); with
//! `--netns NS` the other side runs in that network namespace (`scripts/bench-remote-weights`
//! makes one behind a link with delay and loss: `tc netem`, or `scripts/slow-link` without it).
//!
//! Both re-run this binary for the other side (`--role producer|subscriber`).

use super::{BenchArgs, NetLink};
use anyhow::{Context, Result, bail};
use apex_actor::outbox::Outbox;
use apex_envs::VecEnv;
use apex_nets::burn::tensor::Device;
use apex_nets::{Activation, Actor, ActorKind, Arch, Policy, PolicySpec, TorsoConfig};
use apex_process::endpoint;
use apex_proto::wire::{TransitionBatch, WeightSnapshot};
use apex_proto::{BoxSpace, RunId, RunSpec, Service};
use apex_proto::{TransitionBuf, Transitions};
use apex_replay::segments::{self, SegmentMeta};
use apex_run::launch::{dies_with_parent, sibling, signal};
use apex_telemetry::{Metrics, fetch, scrape_value};
use apex_transport::{Link, TlsFiles, TransportConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::io::{BufRead, BufReader, Write};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

const OBS: usize = 17;
const ACT: usize = 6;

fn now_ns() -> u128 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos())
}

fn run_id(tag: &str) -> Result<RunId> {
    Ok(RunId::new(&format!("bench-{tag}-{}", std::process::id()))?)
}

/// Kills the children when the bench ends, however it ends.
struct Kids(Vec<Child>);

impl Drop for Kids {
    fn drop(&mut self) {
        for c in &self.0 {
            signal(c, libc::SIGTERM);
        }
        for c in &mut self.0 {
            let _ = c.wait();
        }
    }
}

/// A bench's run directory ([`ingest_spec`], `config` plus a rate limiter that
/// never lets anything be sampled) and, with `--remote`, the zenoh endpoint and certificates
/// the other side uses: the replay listens on `--host` (loopback unless given) for it.
struct Setup {
    dir: tempfile::TempDir,
    /// Where the other side connects, and its certificate directory (tls, quic).
    connect: Option<String>,
    certs: Option<std::path::PathBuf>,
}

impl Setup {
    fn new(args: &BenchArgs, config: &str) -> Result<Self> {
        let dir = tempfile::tempdir()?;
        let spec = ingest_spec(args)?;
        std::fs::write(dir.path().join("spec.json"), serde_json::to_string(&spec)?)?;
        let mut config = format!("{config}[rate_limiter]\nmin_size = 1000000000000\n");
        let (mut connect, mut certs) = (None, None);
        if let Some(link) = args.remote {
            let port = free_port()?;
            let host = args.host.as_deref().unwrap_or("127.0.0.1");
            let listen = match host {
                "127.0.0.1" => host,
                _ => "0.0.0.0",
            };
            config += &format!(
                "[transport]\nlisten = [\"{}/{listen}:{port}\"]\n",
                link.name()
            );
            connect = Some(format!("{}/{host}:{port}", link.name()));
            if link != NetLink::Tcp {
                let d = dir.path().join("certs");
                apex_transport::certs::init(&d)?;
                use apex_transport::certs::{Holder, Validity, issue};
                let router = Holder::Router {
                    hosts: vec![host.to_string()],
                };
                issue(&d, "learner", &router, Validity::YEAR)?;
                issue(&d, "bench", &Holder::Actor, Validity::YEAR)?;
                let t = files(&d, "learner");
                config += &format!(
                    "[transport.tls]\nca = {:?}\ncert = {:?}\nkey = {:?}\n",
                    t.ca, t.cert, t.key
                );
                certs = Some(d);
            } else if listen != "127.0.0.1" {
                config += "insecure = true\n";
            }
        }
        std::fs::write(dir.path().join("config.toml"), config)?;
        Ok(Self {
            dir,
            connect,
            certs,
        })
    }

    /// Starts `apex-replay` for `run`; returns it once its metrics endpoint is up.
    fn replay(&self, run: &RunId) -> Result<(Child, std::net::SocketAddr)> {
        let bin = sibling("apex-replay")?;
        let child = dies_with_parent(&mut Command::new(&bin))
            .arg("--run-dir")
            .arg(self.dir.path())
            .args(["--run-id", run.as_str()])
            .env("RUST_LOG", "warn")
            .spawn()
            .with_context(|| format!("starting {}", bin.display()))?;
        let start = Instant::now();
        loop {
            if let Some(a) = endpoint(self.dir.path(), "replay") {
                return Ok((child, a));
            }
            if start.elapsed() > Duration::from_secs(30) {
                bail!("apex-replay did not start");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// The other side's flags: `--connect` and `--certs` when remote.
    fn remote_args(&self) -> Vec<std::ffi::OsString> {
        let mut a = Vec::new();
        if let Some(e) = &self.connect {
            a.extend(["--connect".into(), e.into()]);
        }
        if let Some(d) = &self.certs {
            a.extend(["--certs".into(), d.into()]);
        }
        a
    }
}

/// The other side's transport: the run's limits (the bench's config leaves them at their
/// defaults) and, remote, the bench's certificate from `certs`.
fn side_config(args: &BenchArgs) -> TransportConfig {
    TransportConfig {
        tls: args.certs.as_deref().map(|d| files(d, "bench")),
        ..TransportConfig::default()
    }
}

/// The other side's link: over zenoh to `connect` (beside its host's relay with `--relay`),
/// or this host's shared memory.
fn other_side(run: &RunId, args: &BenchArgs, name: &str) -> Result<Link> {
    let cfg = side_config(args);
    let Some(e) = args.connect.as_deref() else {
        return Ok(Link::new(run, &cfg, name)?);
    };
    let link = Link::remote(run, &cfg, &[e.to_string()])?;
    Ok(match args.relay {
        true => link.with_host_relay(run, &cfg, name)?,
        false => link,
    })
}

pub fn ingest(args: &BenchArgs) -> Result<()> {
    if let (Some("producer"), Some(id)) = (args.role.as_deref(), &args.run_id) {
        return produce(&RunId::new(id)?, args);
    }
    // Nothing samples: this is the actors → replay path alone.
    let persist = match args.no_persist {
        true => "[persistence]\nenabled = false\n".to_string(),
        false => format!("[persistence]\ncompression = \"{}\"\n", args.compression),
    };
    let setup = Setup::new(
        args,
        &format!("[prioritized]\ncapacity = 1000000\n{persist}"),
    )?;
    for rep in 0..args.reps {
        let run = run_id(&format!("ingest{rep}"))?;
        let (replay, addr) = setup.replay(&run)?;
        let mut kids = Kids(vec![replay]);
        let metric = |name: &str| -> f64 {
            fetch(addr, "/metrics")
                .ok()
                .and_then(|p| scrape_value(&p, name))
                .unwrap_or(0.0)
        };
        let received = || metric("apex_replay_transitions_received_total");
        for _ in 0..args.actors {
            kids.0.push(
                dies_with_parent(&mut Command::new(sibling("apex")?))
                    .args([
                        "bench",
                        "ingest",
                        "--role",
                        "producer",
                        "--run-id",
                        run.as_str(),
                    ])
                    .args([
                        "--rows",
                        &args.rows.to_string(),
                        "--batches",
                        &args.batches.to_string(),
                    ])
                    .args(match args.rollouts {
                        true => vec!["--rollouts", "--env", &args.env],
                        false => vec![],
                    })
                    .args(setup.remote_args())
                    .stdin(Stdio::piped())
                    .stdout(Stdio::piped())
                    .spawn()?,
            );
        }
        // All at once, when every producer holds its batches and its link: one still stepping
        // its envs would take a core from the others' timed sends.
        for producer in kids.0.iter_mut().skip(1) {
            let out = producer.stdout.take().context("producer stdout")?;
            let ready = BufReader::new(out)
                .lines()
                .map_while(Result::ok)
                .any(|l| l == "READY");
            if !ready {
                bail!("a producer ended before it was ready");
            }
        }
        for producer in kids.0.iter_mut().skip(1) {
            let mut go = producer.stdin.take().context("producer stdin")?;
            writeln!(go, "GO")?;
        }
        let total = (args.actors * args.rows * args.batches) as f64;
        // Timed from the first transition in to the last, so start-up does not count. The
        // replay's page is read only at the two ends: during the bulk nothing competes with
        // the replay for the cores but the producers.
        let deadline = Instant::now() + Duration::from_secs(600);
        let until = |done: &dyn Fn(f64) -> bool| -> Result<f64> {
            loop {
                let n = received();
                if done(n) {
                    return Ok(n);
                }
                if Instant::now() > deadline {
                    bail!("the replay took only {n} of {total} transitions");
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        };
        let first = until(&|n| n > 0.0)?;
        let t0 = Instant::now();
        // A producer exits once its last batch is queued; the replay then drains the queues.
        for producer in kids.0.iter_mut().skip(1) {
            producer.wait()?;
        }
        until(&|n| n >= total)?;
        let secs = t0.elapsed().as_secs_f64();
        let rate = (total - first) / secs;
        let segments = setup.dir.path().join(segments::DIR);
        // After the writer's last flush (a second at most).
        std::thread::sleep(Duration::from_millis(1500));
        let writer_s = thread_cpu_s(kids.0[0].id(), "segments");
        // Per row the segments still hold: those FIFO eviction passed are gone.
        let spec = ingest_spec(args)?;
        let meta = SegmentMeta {
            obs_dim: spec.obs_dim(),
            act_dim: spec.act_dim(),
            env: spec.env_id.clone(),
            spec_hash: spec.hash(),
        };
        let (mut disk, mut held) = (0u64, 0u64);
        for (_, path) in segments::list(&segments)? {
            disk += std::fs::metadata(&path)?.len();
            held += segments::read(&path, &meta)?
                .0
                .iter()
                .map(|r| r.record().len() as u64)
                .sum::<u64>();
        }
        // Taken while the writer's queue was full: in memory only, so not part of the figure's
        // promise (0 unless the disk fell behind).
        let not_persisted = metric("apex_replay_not_persisted_total");
        println!(
            "RESULT apex ingest{}{} {} {:.3} actors={} Mtransitions/s disk={:.1} B/transition not_persisted={not_persisted} ({:.0} %) writer={:.3} core-µs/transition data={}",
            args.remote
                .map_or(String::new(), |l| format!("-zenoh-{}", l.name())),
            match (args.no_persist, args.compression.as_str()) {
                (true, _) => "-nopersist".to_string(),
                (false, "zstd") => String::new(),
                (false, c) => format!("-{c}"),
            },
            args.rows,
            rate / 1e6,
            args.actors,
            disk as f64 / held.max(1) as f64,
            100.0 * not_persisted / total,
            // The writer thread's CPU time per transition it wrote.
            1e6 * writer_s / (total - not_persisted).max(1.0),
            match args.rollouts {
                true => &args.env,
                false => "peers",
            }
        );
        drop(kids);
        let _ = std::fs::remove_dir_all(setup.dir.path().join("endpoints"));
        let _ = std::fs::remove_dir_all(&segments);
    }
    Ok(())
}

/// CPU seconds (user and system) the thread `name` of process `pid` has used so far; 0 when
/// it has none (Linux's `/proc/PID/task/TID/stat`, fields 14 and 15).
fn thread_cpu_s(pid: u32, name: &str) -> f64 {
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return 0.0;
    };
    tasks
        .flatten()
        .filter(|t| std::fs::read_to_string(t.path().join("comm")).is_ok_and(|c| c.trim() == name))
        .filter_map(|t| std::fs::read_to_string(t.path().join("stat")).ok())
        .map(|stat| {
            // After the `(comm)` field, which may hold spaces; utime and stime are 12th, 13th.
            let rest = stat.rsplit_once(')').map_or("", |(_, r)| r);
            let f: Vec<f64> = rest
                .split_whitespace()
                .skip(11)
                .take(2)
                .filter_map(|x| x.parse().ok())
                .collect();
            f.iter().sum::<f64>() / ticks
        })
        .sum()
}

fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// The mutual-TLS files of `name` in a certificate directory.
fn files(dir: &std::path::Path, name: &str) -> TlsFiles {
    TlsFiles {
        ca: dir.join("ca.pem"),
        cert: dir.join(format!("{name}.pem")),
        key: dir.join(format!("{name}.key")),
    }
}

/// The run's spaces: the peers' obs/act sizes, or with `--rollouts` those of `--env`.
fn ingest_spec(args: &BenchArgs) -> Result<RunSpec> {
    Ok(match args.rollouts {
        true => apex_envs::make(&args.env)?.spec().clone(),
        false => RunSpec {
            env_id: "bench".into(),
            observation_space: BoxSpace::uniform(OBS, -10.0, 10.0),
            action_space: BoxSpace::uniform(ACT, -1.0, 1.0),
            max_episode_steps: 1000,
            aux_target_dims: None,
        },
    })
}

/// Batches of `--env`'s own transitions a producer sends in turn (`--rollouts`): a batch comes
/// again 64 batches (11 MB of HalfCheetah rows) later, in another of the segments' 4 MiB chunks,
/// which are compressed one by one, so repeats do not flatter the compression.
const ROLLOUT_BATCHES: usize = 64;
/// Envs a rollout producer steps together, as an actor's batch interleaves them.
const ROLLOUT_ENVS: usize = 16;

/// What a producer sends, encoded: the peers' one synthetic batch (row i holds i in obs, 0.5
/// in action, i+1 in next obs), or [`ROLLOUT_BATCHES`] batches of `--env` under uniform
/// random actions.
fn batches(run: &RunId, args: &BenchArgs, actor: u32) -> Result<Vec<Vec<u8>>> {
    let spec = ingest_spec(args)?;
    let (rows, obs_dim, act_dim) = (args.rows, spec.obs_dim(), spec.act_dim());
    let encode = |rows: Transitions| -> Result<Vec<u8>> {
        let batch = TransitionBatch {
            actor,
            stream: actor,
            seq: 0,
            rows,
            priority: None,
        };
        let mut buf = Vec::new();
        batch.encode(run.hash(), obs_dim, act_dim, &mut buf)?;
        Ok(buf)
    };
    if !args.rollouts {
        let i: Vec<f32> = (0..rows).map(|i| i as f32).collect();
        let obs: Vec<f32> = i.iter().flat_map(|&x| [x; OBS]).collect();
        let next_obs: Vec<f32> = i.iter().flat_map(|&x| [x + 1.0; OBS]).collect();
        let terminated: Vec<u8> = (0..rows).map(|k| (k % 1000 == 0) as u8).collect();
        return Ok(vec![encode(Transitions {
            obs: &obs,
            action: &vec![0.5; rows * ACT],
            reward: &i,
            next_obs: &next_obs,
            terminated: &terminated,
            truncated: &vec![0; rows],
        })?]);
    }
    let mut envs = VecEnv::new(ROLLOUT_ENVS, actor.into(), || apex_envs::make(&args.env))?;
    let mut rng = StdRng::seed_from_u64(actor.into());
    let (lo, hi) = (&spec.action_space.low, &spec.action_space.high);
    let mut action = vec![0.0f32; ROLLOUT_ENVS * act_dim];
    let (mut buf, mut out) = (TransitionBuf::default(), Vec::new());
    while out.len() < ROLLOUT_BATCHES {
        for (k, a) in action.iter_mut().enumerate() {
            *a = rng.random_range(lo[k % act_dim]..hi[k % act_dim]);
        }
        let obs = envs.obs().to_vec();
        let step = envs.step(&action)?;
        buf.extend(&Transitions {
            obs: &obs,
            action: &action,
            reward: &step.reward,
            next_obs: &step.next_obs,
            terminated: &step.terminated,
            truncated: &step.truncated,
        });
        if buf.len() >= rows {
            out.push(encode(buf.rows().slice(0, rows, obs_dim, act_dim))?);
            buf.clear();
        }
    }
    Ok(out)
}

fn produce(run: &RunId, args: &BenchArgs) -> Result<()> {
    let cfg = TransportConfig::default();
    let actor = std::process::id();
    // Before the link, so that the clock (from the first transition in) leaves it out.
    let batches = batches(run, args, actor)?;
    let link = other_side(run, args, "bench-producer")?;
    let tx = link.sender(Service::Transitions)?;
    tx.wait_for_receivers(1, Duration::from_secs(30))?;
    println!("READY");
    std::io::stdin()
        .lines()
        .next()
        .context("no GO from the bench")??;
    let acks = link.receiver(Service::Acks)?;
    let mut outbox = Outbox::new(
        (tx, acks),
        (actor, run.hash(), actor),
        cfg.transition_queue,
        1,
        &Metrics::new(),
    );
    for b in 0..args.batches {
        while outbox.full() {
            outbox.pump()?;
            std::thread::sleep(Duration::from_micros(50));
        }
        outbox.push(batches[b % batches.len()].clone());
        outbox.pump()?;
    }
    while !outbox.is_empty() {
        outbox.pump()?;
        std::thread::sleep(Duration::from_micros(200));
    }
    Ok(())
}

/// A policy whose weights file is about `bytes` long (an MLP actor, two layers of U units,
/// U² ≈ bytes / 4), its bytes and its spec's hash: what the learner broadcasts.
fn policy(bytes: usize) -> Result<(Vec<u8>, u64)> {
    let units = ((bytes / 4) as f64).sqrt().max(1.0) as usize;
    let actor = TorsoConfig {
        arch: Arch::Mlp,
        units,
        layers: 2,
        activation: Activation::Relu,
        batch_norm: false,
    };
    let device = Device::flex();
    let net = Actor::new(ActorKind::Gaussian, OBS, ACT, &actor, &device);
    let spec = PolicySpec {
        kind: ActorKind::Gaussian,
        obs_dim: OBS,
        act_dim: ACT,
        ofenet: None,
        actor,
    };
    Ok((Policy::new(None, &net).to_bytes(&spec)?, spec.hash()))
}

pub fn broadcast(args: &BenchArgs) -> Result<()> {
    match (args.role.as_deref(), &args.run_id) {
        (Some("subscriber"), Some(id)) => return subscribe(&RunId::new(id)?, args),
        (Some("relay"), Some(id)) => return relay(&RunId::new(id)?, args),
        _ => {}
    }
    let run = run_id("broadcast")?;
    let setup = Setup::new(args, "")?;
    let mut kids = Kids(Vec::new());
    // Remote: the replay's process relays the weights, as in a run.
    if args.remote.is_some() {
        kids.0.push(setup.replay(&run)?.0);
    }
    let link = Link::new(&run, &TransportConfig::default(), "bench-learner")?;
    let tx = link.sender(Service::Weights)?;
    // The other side: in another network namespace (`--netns`), an actor host behind a real
    // link.
    let side = |role: &str| -> Result<Command> {
        let mut cmd = match &args.netns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(sibling("apex")?);
                c
            }
            None => Command::new(sibling("apex")?),
        };
        dies_with_parent(&mut cmd)
            .args([
                "bench",
                "broadcast",
                "--role",
                role,
                "--run-id",
                run.as_str(),
            ])
            .args([
                "--reps",
                &args.reps.to_string(),
                "--steps",
                &args.steps.to_string(),
                "--bytes",
                &args.bytes.to_string(),
            ])
            .args(setup.remote_args())
            .args(args.relay.then_some("--relay"))
            .env("RUST_LOG", "warn");
        Ok(cmd)
    };
    if args.relay {
        kids.0.push(side("relay")?.spawn()?);
    }
    let (got_tx, got) = std::sync::mpsc::channel::<(u64, u128)>();
    for _ in 0..args.actors {
        let mut child = side("subscriber")?.stdout(Stdio::piped()).spawn()?;
        let out = child.stdout.take().context("subscriber stdout")?;
        let got_tx = got_tx.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                let p: Vec<&str> = line.split_whitespace().collect();
                if let ["GOT", v, t] = p[..]
                    && let (Ok(v), Ok(t)) = (v.parse(), t.parse())
                {
                    let _ = got_tx.send((v, t));
                } else if p.first() == Some(&"READY") {
                    let _ = got_tx.send((0, 0));
                }
            }
        });
        kids.0.push(child);
    }
    // Every subscriber connected (and said so) before the first snapshot.
    for _ in 0..args.actors {
        got.recv_timeout(Duration::from_secs(30))
            .context("a subscriber did not come up")?;
    }
    let (payload, config_hash) = policy(args.bytes)?;
    let mut buf = Vec::new();
    let mut version = 0;
    // A slow link (netem) takes many seconds per snapshot.
    let patience = Duration::from_secs(if args.remote.is_some() { 600 } else { 30 });
    if args.remote.is_none() {
        tx.wait_for_receivers(args.actors, Duration::from_secs(30))?;
    } else {
        // zenoh does not count remote subscribers: one untimed snapshot, sent until every
        // subscriber holds it, says they are all connected.
        version = 1;
        WeightSnapshot {
            version,
            config_hash,
            safetensors: payload.clone(),
            eval: None,
        }
        .encode(run.hash(), &mut buf);
        let (mut held, start) = (0, Instant::now());
        while held < args.actors {
            if start.elapsed() > patience {
                bail!("{held} of {} remote subscribers got weights", args.actors);
            }
            tx.send(&buf)?;
            while let Ok((v, _)) = got.recv_timeout(Duration::from_secs(5)) {
                held += (v == version) as usize;
            }
        }
    }
    for _ in 0..args.reps {
        let mut times = Vec::new();
        for _ in 0..args.steps {
            version += 1;
            WeightSnapshot {
                version,
                config_hash,
                safetensors: payload.clone(),
                eval: None,
            }
            .encode(run.hash(), &mut buf);
            let t0 = now_ns();
            tx.send(&buf)?;
            let mut last = t0;
            for _ in 0..args.actors {
                let (v, t) = got.recv_timeout(patience)?;
                if v != version {
                    bail!("subscriber reported version {v}, expected {version}");
                }
                last = last.max(t);
            }
            times.push((last - t0) as f64 / 1e6);
        }
        times.sort_by(f64::total_cmp);
        println!(
            "RESULT apex broadcast{}{} {} {:.3} actors={} ms (median of {})",
            args.remote
                .map_or(String::new(), |l| format!("-zenoh-{}", l.name())),
            if args.relay { "-relay" } else { "" },
            args.bytes,
            times[times.len() / 2],
            args.actors,
            times.len()
        );
    }
    Ok(())
}

/// A remote host's weights relay, as `apex-actor --relay` runs it, until the bench ends.
fn relay(run: &RunId, args: &BenchArgs) -> Result<()> {
    let stop = apex_process::stop_flag()?;
    let connect = [args.connect.clone().context("a relay needs --connect")?];
    apex_actor::relay::relay_weights(&connect, &side_config(args), run, &Metrics::new(), &stop)?;
    Ok(())
}

/// An actor's side: it looks for new weights between steps (here, every 100 µs) and loads
/// the newest into a policy it can act with, as `apex-actor` does.
fn subscribe(run: &RunId, args: &BenchArgs) -> Result<()> {
    // A remote subscriber also gets the publisher's first, untimed snapshot.
    let versions = args.reps * args.steps + args.connect.is_some() as usize;
    let (_, config_hash) = policy(args.bytes)?;
    let device = Device::flex();
    let link = other_side(run, args, "bench-actor")?;
    let rx = link.receiver(Service::Weights)?;
    rx.drain(|_| {})?;
    let mut out = std::io::stdout().lock();
    writeln!(out, "READY")?;
    out.flush()?;
    let mut held = 0;
    while held < versions as u64 {
        let mut newest = None;
        rx.drain(|b| {
            newest = Some(
                WeightSnapshot::view(b, run.hash(), Some(config_hash))
                    .map(|w| (w.version, w.safetensors.to_vec())),
            )
        })?;
        match newest {
            Some(w) => {
                let (version, weights) = w?;
                if version <= held {
                    continue;
                }
                let (policy, _) = Policy::from_bytes(weights, &device)?;
                std::hint::black_box(policy);
                held = version;
                writeln!(out, "GOT {version} {}", now_ns())?;
                out.flush()?;
            }
            None => std::thread::sleep(Duration::from_micros(100)),
        }
    }
    Ok(())
}
