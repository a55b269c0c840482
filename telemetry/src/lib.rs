//! The metrics of one process: counters and gauges registered by name (and labels) in a
//! `prometheus-client` registry, encoded in the OpenMetrics text format and served on
//! `/metrics` by a small HTTP thread (no async runtime). Updating a metric is one relaxed
//! atomic operation, so hot loops count freely.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter as PCounter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge as PGauge;
use prometheus_client::registry::Registry;
use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex};
use std::time::Duration;

type Labels = Vec<(String, String)>;
type F64Gauge = PGauge<f64, AtomicU64>;
type F64Counter = PCounter<f64, AtomicU64>;

/// A monotonically increasing count.
#[derive(Clone)]
pub struct Counter(PCounter);

impl Counter {
    pub fn inc(&self, n: u64) {
        self.0.inc_by(n);
    }

    pub fn get(&self) -> u64 {
        self.0.get()
    }

    /// Follows `total`, a count kept elsewhere (another process, the transport), whose value
    /// at the last call is `last`: adds what it grew by; a total that started over (smaller
    /// than `last`: its process restarted) counts from zero.
    pub fn follow(&self, last: &mut u64, total: u64) {
        self.inc(total.checked_sub(*last).unwrap_or(total));
        *last = total;
    }
}

/// A value that goes up and down.
#[derive(Clone)]
pub struct Gauge(F64Gauge);

impl Gauge {
    pub fn set(&self, v: f64) {
        self.0.set(v);
    }
}

/// Time spent, summed: a counter of seconds.
#[derive(Clone)]
pub struct Seconds(F64Counter);

impl Seconds {
    pub fn add(&self, d: Duration) {
        self.0.inc_by(d.as_secs_f64());
    }
}

/// A gauge starts at NaN: no value yet.
fn nan_gauge() -> F64Gauge {
    let g = F64Gauge::default();
    g.set(f64::NAN);
    g
}

#[derive(Clone)]
enum Kind {
    Counter(Family<Labels, PCounter>),
    Gauge(Family<Labels, F64Gauge, fn() -> F64Gauge>),
    Seconds(Family<Labels, F64Counter>),
}

impl Kind {
    fn name(&self) -> &'static str {
        match self {
            Self::Counter(_) => "counter",
            Self::Gauge(_) => "gauge",
            Self::Seconds(_) => "seconds counter",
        }
    }
}

#[derive(Default)]
struct Inner {
    registry: Registry,
    families: HashMap<&'static str, Kind>,
}

/// The registry (Prometheus' own, `prometheus-client`); clones share it. A series is created
/// on first use of its name and labels; the same name and labels give the same series.
#[derive(Clone, Default)]
pub struct Metrics(Arc<Mutex<Inner>>);

fn labels(l: &[(&str, &str)]) -> Labels {
    l.iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

impl Metrics {
    pub fn new() -> Self {
        Self::default()
    }

    /// The family `name`, registered as `make()` makes it on first use. A name registered
    /// with another type is a bug in the caller, not input: it panics naming both.
    fn family(&self, name: &'static str, help: &'static str, make: fn() -> Kind) -> Kind {
        let mut inner = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let want = make();
        if let Some(k) = inner.families.get(name) {
            assert_eq!(
                k.name(),
                want.name(),
                "metric {name} registered as a {} and as a {}",
                k.name(),
                want.name()
            );
            return k.clone();
        }
        // The encoder appends `_total` to counters and a full stop to help texts.
        let base = name.strip_suffix("_total").unwrap_or(name);
        let help = help.strip_suffix('.').unwrap_or(help);
        match &want {
            Kind::Counter(f) => inner.registry.register(base, help, f.clone()),
            Kind::Gauge(f) => inner.registry.register(name, help, f.clone()),
            Kind::Seconds(f) => inner.registry.register(base, help, f.clone()),
        }
        inner.families.insert(name, want.clone());
        want
    }

    /// The counter `name{labels}` (`name` ends in `_total`), created at 0 on first use.
    pub fn counter(
        &self,
        name: &'static str,
        help: &'static str,
        labels: &[(&str, &str)],
    ) -> Counter {
        match self.family(name, help, || Kind::Counter(Family::default())) {
            Kind::Counter(f) => Counter(f.get_or_create_owned(&self::labels(labels))),
            _ => unreachable!("family() checked the kind"),
        }
    }

    /// The gauge `name{labels}`, created at NaN (no value yet) on first use.
    pub fn gauge(&self, name: &'static str, help: &'static str, labels: &[(&str, &str)]) -> Gauge {
        let make = || Kind::Gauge(Family::new_with_constructor(nan_gauge as fn() -> F64Gauge));
        match self.family(name, help, make) {
            Kind::Gauge(f) => Gauge(f.get_or_create_owned(&self::labels(labels))),
            _ => unreachable!("family() checked the kind"),
        }
    }

    /// The counter of seconds `name` (`…_seconds_total`), created at 0 on first use.
    pub fn seconds(&self, name: &'static str, help: &'static str) -> Seconds {
        match self.family(name, help, || Kind::Seconds(Family::default())) {
            Kind::Seconds(f) => Seconds(f.get_or_create_owned(&Vec::new())),
            _ => unreachable!("family() checked the kind"),
        }
    }

    /// Every series in the OpenMetrics text format, which Prometheus scrapes.
    pub fn render(&self) -> String {
        let inner = self.0.lock().unwrap_or_else(|p| p.into_inner());
        let mut out = String::new();
        if let Err(e) = encode(&mut out, &inner.registry) {
            tracing::error!(error = %e, "metrics encoding failed");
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
            (
                "200 OK",
                "application/openmetrics-text; version=1.0.0; charset=utf-8",
                self.render(),
            )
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
        m.seconds("apex_wait_seconds_total", "Time waited.")
            .add(Duration::from_millis(1500));
        let _ = m.gauge("apex_help", "Help with \\ and\na newline.", &[]);
        let text = m.render();
        assert!(
            text.contains("# TYPE apex_test counter\napex_test_total 4\n"),
            "{text}"
        );
        assert!(text.contains("apex_wait_seconds_total 1.5"), "{text}");
        assert!(text.contains("apex_size 2.5"), "{text}");
        assert!(text.contains("apex_help NaN"), "{text}");
        assert!(!text.contains("newline.\n\n"), "help is escaped: {text}");
        assert!(text.ends_with("# EOF\n"), "{text}");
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

    #[test]
    #[should_panic(expected = "registered as a counter and as a gauge")]
    fn one_name_is_one_type() {
        let m = Metrics::new();
        m.counter("apex_thing_total", "A count.", &[]);
        m.gauge("apex_thing_total", "A value.", &[]);
    }
}
