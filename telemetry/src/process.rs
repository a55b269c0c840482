//! What every apex binary does on start: logging, a stop flag raised by SIGINT/SIGTERM, and
//! its metrics server, whose address it writes to `<run-dir>/endpoints/<role>.metrics` so the
//! launcher, tests and Prometheus file discovery can find a port picked at random.

use crate::Metrics;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

/// Logs to stderr; `RUST_LOG` filters (default `info`).
pub fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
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

/// Serves `metrics` on `127.0.0.1:port` (0 = a free port), logs the address and records it in
/// `<run_dir>/endpoints/<role>.metrics`.
pub fn serve_metrics(
    metrics: &Metrics,
    run_dir: &Path,
    role: &str,
    port: u16,
) -> std::io::Result<SocketAddr> {
    let addr = metrics.serve(SocketAddr::from(([127, 0, 0, 1], port)))?;
    let dir = run_dir.join("endpoints");
    std::fs::create_dir_all(&dir)?;
    let tmp = dir.join(format!(".{role}.metrics.tmp"));
    std::fs::write(&tmp, format!("{addr}\n"))?;
    std::fs::rename(&tmp, dir.join(format!("{role}.metrics")))?;
    tracing::info!(role, "metrics on http://{addr}/metrics");
    Ok(addr)
}

/// The metrics address `role` recorded in `run_dir`, once it has.
pub fn endpoint(run_dir: &Path, role: &str) -> Option<SocketAddr> {
    let text =
        std::fs::read_to_string(run_dir.join("endpoints").join(format!("{role}.metrics"))).ok()?;
    text.trim().parse().ok()
}
