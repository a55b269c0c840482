//! The metrics of one process: counters and gauges registered by name (and labels), rendered
//! in Prometheus' text format (0.0.4) and served on `/metrics` by a small HTTP thread. Updating
//! a metric is one relaxed atomic operation, so hot loops count freely.

use std::fmt::Write as _;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Counter,
    Gauge,
}

struct Series {
    name: &'static str,
    help: &'static str,
    kind: Kind,
    labels: String,
    /// Counter: the count; gauge: f64 bits.
    value: Arc<AtomicU64>,
}

/// A monotonically increasing count.
#[derive(Clone)]
pub struct Counter(Arc<AtomicU64>);

impl Counter {
    pub fn inc(&self, n: u64) {
        self.0.fetch_add(n, Ordering::Relaxed);
    }

    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// A value that goes up and down.
#[derive(Clone)]
pub struct Gauge(Arc<AtomicU64>);

impl Gauge {
    pub fn set(&self, v: f64) {
        self.0.store(v.to_bits(), Ordering::Relaxed);
    }
}

/// The registry; clones share it.
#[derive(Clone, Default)]
pub struct Metrics {
    series: Arc<Mutex<Vec<Series>>>,
}

fn render_labels(labels: &[(&str, &str)]) -> String {
    if labels.is_empty() {
        return String::new();
    }
    let body: Vec<String> = labels
        .iter()
        .map(|(k, v)| {
            let v = v
                .replace('\\', "\\\\")
                .replace('"', "\\\"")
                .replace('\n', "\\n");
            format!("{k}=\"{v}\"")
        })
        .collect();
    format!("{{{}}}", body.join(","))
}

impl Metrics {
    pub fn new() -> Self {
        Self::default()
    }

    fn register(
        &self,
        name: &'static str,
        help: &'static str,
        kind: Kind,
        labels: &[(&str, &str)],
        init: u64,
    ) -> Arc<AtomicU64> {
        let labels = render_labels(labels);
        let mut series = self.series.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(s) = series.iter().find(|s| s.name == name && s.labels == labels) {
            return s.value.clone();
        }
        let value = Arc::new(AtomicU64::new(init));
        series.push(Series {
            name,
            help,
            kind,
            labels,
            value: value.clone(),
        });
        value
    }

    /// The counter `name{labels}`, created at 0 on first use.
    pub fn counter(
        &self,
        name: &'static str,
        help: &'static str,
        labels: &[(&str, &str)],
    ) -> Counter {
        Counter(self.register(name, help, Kind::Counter, labels, 0))
    }

    /// The gauge `name{labels}`, created at NaN (no value yet) on first use.
    pub fn gauge(&self, name: &'static str, help: &'static str, labels: &[(&str, &str)]) -> Gauge {
        Gauge(self.register(name, help, Kind::Gauge, labels, f64::NAN.to_bits()))
    }

    /// Every series in Prometheus text format, grouped by name.
    pub fn render(&self) -> String {
        let series = self.series.lock().unwrap_or_else(|p| p.into_inner());
        let mut names: Vec<&'static str> = Vec::new();
        for s in series.iter() {
            if !names.contains(&s.name) {
                names.push(s.name);
            }
        }
        let mut out = String::new();
        for name in names {
            let mut first = true;
            for s in series.iter().filter(|s| s.name == name) {
                if first {
                    let kind = match s.kind {
                        Kind::Counter => "counter",
                        Kind::Gauge => "gauge",
                    };
                    let _ = writeln!(out, "# HELP {name} {}\n# TYPE {name} {kind}", s.help);
                    first = false;
                }
                let raw = s.value.load(Ordering::Relaxed);
                let _ = match s.kind {
                    Kind::Counter => writeln!(out, "{name}{} {raw}", s.labels),
                    Kind::Gauge => {
                        writeln!(out, "{name}{} {}", s.labels, fmt_f64(f64::from_bits(raw)))
                    }
                };
            }
        }
        out
    }

    /// Serves `GET /metrics` on `addr` (port 0 picks a free port) from a background thread;
    /// returns the bound address.
    pub fn serve(&self, addr: SocketAddr) -> std::io::Result<SocketAddr> {
        let listener = TcpListener::bind(addr)?;
        let bound = listener.local_addr()?;
        let metrics = self.clone();
        std::thread::Builder::new()
            .name("metrics".into())
            .spawn(move || {
                for stream in listener.incoming().flatten() {
                    if let Err(e) = metrics.answer(stream) {
                        tracing::debug!(error = %e, "metrics request failed");
                    }
                }
            })?;
        Ok(bound)
    }

    fn answer(&self, mut stream: TcpStream) -> std::io::Result<()> {
        stream.set_read_timeout(Some(Duration::from_secs(2)))?;
        stream.set_write_timeout(Some(Duration::from_secs(2)))?;
        // The request line is all we need; read until the end of the headers or 8 KiB.
        let mut buf = [0u8; 8192];
        let mut len = 0;
        while len < buf.len() {
            let n = stream.read(&mut buf[len..])?;
            if n == 0 {
                break;
            }
            len += n;
            if buf[..len].windows(4).any(|w| w == b"\r\n\r\n") {
                break;
            }
        }
        let request = String::from_utf8_lossy(&buf[..len]);
        let target = request.lines().next().unwrap_or("");
        let (status, ctype, body) = if target.starts_with("GET /metrics ") {
            ("200 OK", "text/plain; version=0.0.4", self.render())
        } else if target.starts_with("GET ") {
            ("404 Not Found", "text/plain", "try /metrics\n".to_string())
        } else {
            ("400 Bad Request", "text/plain", "bad request\n".to_string())
        };
        let head = format!(
            "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
            body.len()
        );
        stream.write_all(head.as_bytes())?;
        stream.write_all(body.as_bytes())
    }
}

fn fmt_f64(v: f64) -> String {
    if v.is_nan() {
        "NaN".into()
    } else if v.is_infinite() {
        if v > 0.0 {
            "+Inf".into()
        } else {
            "-Inf".into()
        }
    } else {
        format!("{v}")
    }
}

/// `GET path` against a metrics server; for tests and the launcher's checks.
pub fn fetch(addr: SocketAddr, path: &str) -> std::io::Result<String> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2))?;
    s.set_read_timeout(Some(Duration::from_secs(5)))?;
    write!(s, "GET {path} HTTP/1.1\r\nHost: localhost\r\n\r\n")?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    Ok(out)
}

/// The value of `name{labels}` (labels as rendered, e.g. `{reason="truncated"}`, or "") in a
/// Prometheus text page.
pub fn scrape_value(page: &str, series: &str) -> Option<f64> {
    page.lines().filter(|l| !l.starts_with('#')).find_map(|l| {
        l.strip_prefix(series)?
            .strip_prefix(' ')?
            .trim()
            .parse()
            .ok()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_prometheus_text_and_serves_it() {
        let m = Metrics::new();
        let c = m.counter("apex_test_total", "Things counted.", &[]);
        let bad = m.counter(
            "apex_rejected_total",
            "Rejected.",
            &[("reason", "truncated")],
        );
        let g = m.gauge("apex_size", "Current size.", &[]);
        c.inc(3);
        bad.inc(1);
        g.set(2.5);
        // The same name and labels give the same series.
        m.counter("apex_test_total", "Things counted.", &[]).inc(1);
        let text = m.render();
        assert!(
            text.contains("# TYPE apex_test_total counter\napex_test_total 4\n"),
            "{text}"
        );
        assert!(
            text.contains("apex_rejected_total{reason=\"truncated\"} 1"),
            "{text}"
        );
        let addr = m.serve("127.0.0.1:0".parse().unwrap()).unwrap();
        assert_ne!(addr.port(), 0);
        let page = fetch(addr, "/metrics").unwrap();
        assert!(page.starts_with("HTTP/1.1 200 OK"), "{page}");
        assert_eq!(scrape_value(&page, "apex_size"), Some(2.5));
        assert_eq!(
            scrape_value(&page, "apex_rejected_total{reason=\"truncated\"}"),
            Some(1.0)
        );
        // Garbage and other paths are answered, and the server keeps serving.
        let mut s = TcpStream::connect(addr).unwrap();
        s.write_all(b"\x00\x01garbage\r\n\r\n").unwrap();
        let mut reply = String::new();
        s.read_to_string(&mut reply).unwrap();
        assert!(reply.starts_with("HTTP/1.1 400"), "{reply}");
        assert!(fetch(addr, "/other").unwrap().starts_with("HTTP/1.1 404"));
        assert!(
            fetch(addr, "/metrics")
                .unwrap()
                .contains("apex_test_total 4")
        );
    }
}
