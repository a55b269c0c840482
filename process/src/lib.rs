//! What every apex binary does on start: the flags of a run ([`RunArgs`]), logging, a stop
//! flag raised by SIGINT/SIGTERM, and its metrics server, whose address it writes to
//! `<run-dir>/endpoints/<role>.metrics` (the bare `host:port`, for the launcher and tests) and
//! `<role>.json` (a Prometheus `file_sd` target group; also to `[metrics] file_sd_dir`), so a
//! port picked at random can still be found and scraped. A process that ends cleanly takes its
//! target groups back; one that crashed leaves them, so Prometheus sees it down.

use apex_proto::RunId;
use apex_proto::services::BadRunId;
use apex_telemetry::Metrics;
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::Path;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// The flags every process of a run takes.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// Run directory holding config.toml and spec.json.
    #[arg(long)]
    pub run_dir: PathBuf,
    /// Run id: every process of the run must use the same (default: the run directory's name).
    #[arg(long)]
    pub run_id: Option<String>,
    /// Port of /metrics on 127.0.0.1 (default: from [metrics] of the config; 0 = a free one,
    /// written to DIR/endpoints/).
    #[arg(long)]
    pub metrics_port: Option<u16>,
}

impl RunArgs {
    pub fn run_id(&self) -> Result<RunId, BadRunId> {
        match &self.run_id {
            Some(id) => RunId::new(id),
            None => Ok(RunId::of_dir(&self.run_dir)),
        }
    }

    /// Starts serving `metrics` for `role` of run `run`, on `--metrics-port` or the config's
    /// port.
    pub fn serve(
        &self,
        metrics: &Metrics,
        cfg: &MetricsConfig,
        role: &str,
        run: &RunId,
    ) -> std::io::Result<Endpoint> {
        let port = self.metrics_port.unwrap_or_else(|| cfg.port(role));
        let sd = cfg.file_sd_dir.as_deref();
        serve_metrics(metrics, &self.run_dir, role, run, port, sd)
    }
}

/// Where the processes of a run serve `/metrics` (`[metrics]` of the run config).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    /// The replay serves on this port of 127.0.0.1, the learner on the next, actor `i` on
    /// `base_port + 2 + i`. 0 = every process picks a free port (recorded in
    /// `<run-dir>/endpoints/<role>.metrics` and logged).
    pub base_port: u16,
    /// Also write each process's target group to `<file_sd_dir>/<run>-<role>.json`: one
    /// directory that a Prometheus `file_sd` glob reads for every run (a glob may hold a `*`
    /// only in its last element, so `runs/*/endpoints/*.json` is refused). Unset: only the
    /// run directory's own `endpoints/`.
    pub file_sd_dir: Option<PathBuf>,
}

impl MetricsConfig {
    /// The port of `role` (`replay`, `learner`, `actor-<i>`); 0 = a free one.
    pub fn port(&self, role: &str) -> u16 {
        if self.base_port == 0 {
            return 0;
        }
        let offset = match role {
            "replay" => 0,
            "learner" => 1,
            other => other
                .strip_prefix("actor-")
                .and_then(|i| i.parse::<u16>().ok())
                .map_or(0, |i| 2 + i),
        };
        self.base_port.saturating_add(offset)
    }
}

/// Logs to stderr; `RUST_LOG` filters (default `info`).
pub fn init_logging() {
    init_logging_to(std::io::stderr);
}

/// Logs to `writer` (say, stderr around a progress bar); `RUST_LOG` filters (default `info`,
/// with zenoh's session chatter at `warn`). Refusals of the run's zenoh access control are
/// counted whatever the filter ([`apex_transport::acl`]).
pub fn init_logging_to<W>(writer: W)
where
    W: for<'w> tracing_subscriber::fmt::MakeWriter<'w> + Send + Sync + 'static,
{
    use tracing_subscriber::Layer;
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn"));
    let _ = tracing_subscriber::registry()
        .with(apex_transport::acl::layer())
        .with(
            tracing_subscriber::fmt::layer()
                .with_writer(writer)
                // Colours only on a terminal: logs of the launched roles go to files.
                .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
                .with_filter(filter),
        )
        .try_init();
}

/// A flag that SIGINT and SIGTERM set; the main loop checks it and shuts down cleanly.
pub fn stop_flag() -> std::io::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone())?;
    }
    Ok(stop)
}

/// A process's served metrics: its address, and the target groups that dropping it (at a
/// clean exit) removes.
#[must_use = "held until the process ends: dropped, it takes the Prometheus targets back"]
pub struct Endpoint {
    pub addr: SocketAddr,
    targets: Vec<PathBuf>,
}

impl Drop for Endpoint {
    fn drop(&mut self) {
        for t in &self.targets {
            let _ = std::fs::remove_file(t);
        }
    }
}

/// Serves `metrics` on `127.0.0.1:port` (0 = a free port), logs the address and records it in
/// `<run_dir>/endpoints/<role>.metrics`, with its Prometheus target group beside it and in
/// `file_sd_dir` (as `<run-id>-<run>-<role>.json`). Its series are labelled `run` (the directory's name)
/// and `run_id` (the run's id, which processes on other hosts share). A process whose disk is
/// full still starts (a replay restarted after a crash, say): the address is then only in its
/// log, with the reason.
pub fn serve_metrics(
    metrics: &Metrics,
    run_dir: &Path,
    role: &str,
    run_id: &RunId,
    port: u16,
    file_sd_dir: Option<&Path>,
) -> std::io::Result<Endpoint> {
    let addr = metrics.serve(SocketAddr::from(([127, 0, 0, 1], port)))?;
    tracing::info!(role, "metrics on http://{addr}/metrics");
    let dir = run_dir.join("endpoints");
    let run = run_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let sd = serde_json::json!([{
        "targets": [addr.to_string()],
        "labels": { "job": "apex", "role": role, "run": run, "run_id": run_id.as_str() },
    }]);
    let mut targets = vec![dir.join(format!("{role}.json"))];
    // Unique per run, directory and role: several actors of one host share a role name.
    let shared = format!("{}-{run}-{role}.json", run_id.as_str());
    targets.extend(file_sd_dir.map(|d| d.join(shared)));
    // Written whole: a reader never sees half an address.
    let record = |path: &Path, text: String| -> std::io::Result<()> {
        std::fs::create_dir_all(path.parent().unwrap_or(Path::new(".")))?;
        apex_proto::write_atomic(path, text)
    };
    let written = std::iter::once((dir.join(format!("{role}.metrics")), format!("{addr}\n")))
        .chain(targets.iter().map(|t| (t.clone(), format!("{sd}\n"))))
        .map(|(path, text)| record(&path, text).map_err(|e| (path, e)))
        .collect::<Vec<_>>();
    for (path, e) in written.into_iter().filter_map(Result::err) {
        tracing::warn!(error = %e, path = %path.display(), "could not record the metrics address");
    }
    Ok(Endpoint { addr, targets })
}

/// The metrics address `role` recorded in `run_dir`, once it has.
pub fn endpoint(run_dir: &Path, role: &str) -> Option<SocketAddr> {
    let text =
        std::fs::read_to_string(run_dir.join("endpoints").join(format!("{role}.metrics"))).ok()?;
    text.trim().parse().ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_are_recorded_for_the_launcher_and_for_prometheus() {
        let dir = tempfile::tempdir().unwrap();
        let m = Metrics::new();
        let run = dir.path().join("run-7");
        let shared = dir.path().join("targets");
        let id = RunId::new("run-7-1234").unwrap();
        let served = serve_metrics(&m, &run, "actor-3", &id, 0, Some(&shared)).unwrap();
        let addr = served.addr;
        assert_eq!(endpoint(&run, "actor-3"), Some(addr));
        let targets = [
            run.join("endpoints/actor-3.json"),
            shared.join("run-7-1234-run-7-actor-3.json"),
        ];
        for t in &targets {
            let sd = std::fs::read_to_string(t).unwrap();
            let v: serde_json::Value = serde_json::from_str(&sd).unwrap();
            assert_eq!(v[0]["targets"][0], addr.to_string());
            assert_eq!(v[0]["labels"]["role"], "actor-3");
            assert_eq!(v[0]["labels"]["run"], "run-7");
            assert_eq!(v[0]["labels"]["run_id"], "run-7-1234");
        }
        // A clean exit takes the targets back; the address stays for whoever reads it.
        drop(served);
        assert!(targets.iter().all(|t| !t.exists()), "{targets:?}");
        assert_eq!(endpoint(&run, "actor-3"), Some(addr));
        let ports = MetricsConfig {
            base_port: 9100,
            ..MetricsConfig::default()
        };
        assert_eq!(
            (
                ports.port("replay"),
                ports.port("learner"),
                ports.port("actor-3")
            ),
            (9100, 9101, 9105)
        );
        assert_eq!(MetricsConfig::default().port("learner"), 0);
    }
}
