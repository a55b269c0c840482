//! deploy/prometheus/ and deploy/grafana/ against a real Prometheus (Debian's, by
//! scripts/setup-prometheus): it finds every process of a live distributed Pendulum run, and a
//! weights relay beside it, through `[metrics] file_sd_dir`; loads the rules without an error;
//! every series a rule reads exists on the live run, and every query of every dashboard panel
//! returns a series, so a rule or a panel naming a metric (or a label) that apex does not
//! export fails here. A clean stop takes the targets back.

use apex_proto::{RunId, Service};
use apex_tests::{Child, apex_bin, bin, free_port, wait_for};
use apex_transport::{Link, TransportConfig};
use std::net::SocketAddr;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn repo() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."))
}

/// deploy/prometheus.yml as shipped, scraping `targets` and reading the repository's rules,
/// every second instead of every 5 and 15.
fn prometheus_config(targets: &Path) -> String {
    let shipped = std::fs::read_to_string(repo().join("deploy/prometheus.yml")).unwrap();
    let rules = repo().join("deploy/prometheus/rules.yml");
    let config = shipped
        .replace("/srv/apex/targets", targets.to_str().unwrap())
        .replace("\"prometheus/rules.yml\"", &format!("{rules:?}"))
        .replace("scrape_interval: 5s", "scrape_interval: 1s")
        .replace("evaluation_interval: 15s", "evaluation_interval: 1s")
        .replace("refresh_interval: 10s", "refresh_interval: 1s");
    assert!(config.contains(targets.to_str().unwrap()), "{config}");
    config
}

/// A query string's value, percent-encoded.
fn encoded(q: &str) -> String {
    q.bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'_' | b'.' | b'~' => {
                (b as char).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// Prometheus' answer to GET `path`, its `data`. HTTP/1.0: the answer ends with the
/// connection, not in chunks.
fn api(addr: SocketAddr, path: &str) -> Option<serde_json::Value> {
    use std::io::{Read, Write};
    let mut s = std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(10))).ok()?;
    write!(s, "GET {path} HTTP/1.0\r\nHost: localhost\r\n\r\n").ok()?;
    let mut answer = String::new();
    s.read_to_string(&mut answer).ok()?;
    let (_, body) = answer.split_once("\r\n\r\n")?;
    let v: serde_json::Value = serde_json::from_str(body).ok()?;
    (v["status"] == "success").then(|| v["data"].clone())
}

/// How many series `expr` gives now.
fn series(addr: SocketAddr, expr: &str) -> usize {
    api(addr, &format!("/api/v1/query?query={}", encoded(expr)))
        .and_then(|d| d["result"].as_array().map(Vec::len))
        .unwrap_or(0)
}

/// The series selectors of a PromQL expression that name apex's metrics, its recorded series
/// (`apex:…`) or `up`, with their label matchers: `rate(apex_x_total{role="replay"}[1m]) > 0` → `apex_x_total{role="replay"}`.
fn selectors(expr: &str) -> Vec<String> {
    let b = expr.as_bytes();
    let (mut out, mut i) = (Vec::new(), 0);
    while i < b.len() {
        let ident = |c: u8| c.is_ascii_alphanumeric() || c == b'_' || c == b':';
        if !ident(b[i]) || (i > 0 && ident(b[i - 1])) {
            i += 1;
            continue;
        }
        let start = i;
        while i < b.len() && ident(b[i]) {
            i += 1;
        }
        let name = &expr[start..i];
        let quoted = expr[..start].matches('"').count() % 2 == 1;
        if quoted || !(name.starts_with("apex_") || name.starts_with("apex:") || name == "up") {
            continue;
        }
        let mut selector = name.to_string();
        if b.get(i) == Some(&b'{') {
            let end = expr[i..].find('}').map_or(b.len(), |e| i + e + 1);
            selector.push_str(&expr[i..end]);
            i = end;
        }
        out.push(selector);
    }
    out
}

#[test]
fn every_series_the_rules_and_the_dashboard_read_exists_on_a_live_run_scraped_through_file_sd() {
    assert_eq!(
        selectors(
            r#"sum by (run) (rate(apex_a_total{role="replay",x="y"}[1m])) or up{job="apex"} > apex:b"#
        ),
        [
            "apex_a_total{role=\"replay\",x=\"y\"}",
            "up{job=\"apex\"}",
            "apex:b"
        ]
    );
    let dir = tempfile::tempdir().unwrap();
    let targets = dir.path().join("targets");
    let run = dir.path().join("run");
    let cfg = dir.path().join("run.toml");
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    std::fs::write(
        &cfg,
        format!("[metrics]\nfile_sd_dir = {targets:?}\n[transport]\nlisten = [{endpoint:?}]\n"),
    )
    .unwrap();
    let mut launcher = Child::spawn(
        Command::new(apex_bin())
            .args(["train", "--actors", "2", "--steps", "100000000", "--quiet"])
            .arg("--run-dir")
            .arg(&run)
            .arg("--config")
            .arg(&cfg)
            .env("RUST_LOG", "warn"),
    );
    let prom_yml = dir.path().join("prometheus.yml");
    std::fs::write(&prom_yml, prometheus_config(&targets)).unwrap();
    let addr = SocketAddr::from(([127, 0, 0, 1], free_port()));
    let _prometheus = Child::spawn(
        Command::new("prometheus")
            .arg(format!("--config.file={}", prom_yml.display()))
            .arg(format!(
                "--storage.tsdb.path={}",
                dir.path().join("tsdb").display()
            ))
            .arg(format!("--web.listen-address={addr}"))
            .stderr(std::fs::File::create(dir.path().join("prometheus.log")).unwrap()),
    );
    // The replay's refusals exist once it has refused something: a garbage batch.
    let id = wait_for("the run id", Duration::from_secs(30), || {
        std::fs::read_to_string(run.join("run-id")).ok()
    });
    let link = Link::new(
        &RunId::new(id.trim()).unwrap(),
        &TransportConfig::default(),
        "test-garbage",
    )
    .unwrap();
    let tx = link.sender(Service::Transitions).unwrap();
    tx.wait_for_receivers(1, Duration::from_secs(60)).unwrap();
    tx.send(b"garbage, not a batch").unwrap();
    // The weights relay of an actor host (here the same one), for the dashboard's relay row.
    let mut relay = Child::spawn(
        Command::new(bin("apex-actor"))
            .args(["--connect", &endpoint, "--run-id", id.trim(), "--relay"])
            .arg("--run-dir")
            .arg(dir.path().join("relay"))
            .arg("--file-sd-dir")
            .arg(&targets)
            .env("RUST_LOG", "warn"),
    );

    // Every process of the run, found through the file_sd directory and up.
    let roles = ["replay", "learner", "actor-0", "actor-1", "relay"];
    wait_for(
        "Prometheus to scrape the run",
        Duration::from_secs(120),
        || {
            let t = api(addr, "/api/v1/targets")?;
            let up: Vec<&str> = t["activeTargets"]
                .as_array()?
                .iter()
                .filter(|t| t["health"] == "up")
                .filter_map(|t| t["labels"]["role"].as_str())
                .collect();
            roles.iter().all(|r| up.contains(r)).then_some(())
        },
    );
    // Every rule loaded and evaluated without an error, and every series it reads exists.
    let rules = wait_for("the rules to be evaluated", Duration::from_secs(60), || {
        let groups = api(addr, "/api/v1/rules")?["groups"].as_array()?.clone();
        let rules: Vec<serde_json::Value> = groups
            .iter()
            .flat_map(|g| g["rules"].as_array().cloned().unwrap_or_default())
            .collect();
        let evaluated = rules.iter().all(|r| {
            r["lastEvaluation"]
                .as_str()
                .is_some_and(|t| !t.starts_with("0001"))
        });
        (!rules.is_empty() && evaluated).then_some(rules)
    });
    let shipped = std::fs::read_to_string(repo().join("deploy/prometheus/rules.yml")).unwrap();
    let written = shipped.matches("- record:").count() + shipped.matches("- alert:").count();
    assert_eq!(
        rules.len(),
        written,
        "the rules of deploy/prometheus/rules.yml"
    );
    for r in &rules {
        assert_eq!(r["health"], "ok", "{r}");
        let query = r["query"].as_str().unwrap();
        let mut read = selectors(query);
        if r["type"] == "recording" {
            read.push(r["name"].as_str().unwrap().to_string());
        }
        assert!(!read.is_empty(), "{query}");
        // The learner's and the actors' series come with their first update and link.
        for s in read {
            let what = format!("a series of {s} (in {query}) on the live run");
            wait_for(&what, Duration::from_secs(60), || {
                (series(addr, &s) > 0).then_some(())
            });
        }
    }

    // Every query of every panel gives a series: the run's directory name for $run, its id
    // for $run_id, every actor for $actor.
    let dashboard: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("deploy/grafana/dashboards/apex.json")).unwrap(),
    )
    .unwrap();
    let fill = |q: &str| {
        q.replace("$run_id", id.trim())
            .replace("$run", "run")
            .replace("$actor", ".*")
    };
    let panels = dashboard["panels"].as_array().unwrap();
    let queries: Vec<(String, String)> = panels
        .iter()
        .flat_map(|p| {
            let title = p["title"].as_str().unwrap_or_default().to_string();
            let targets = p["targets"].as_array().cloned().unwrap_or_default();
            targets
                .into_iter()
                .map(move |t| (title.clone(), fill(t["expr"].as_str().unwrap())))
        })
        .collect();
    assert!(queries.len() >= 20, "{}", queries.len());
    for (title, q) in &queries {
        let what = format!("a series of panel {title:?}: {q}");
        wait_for(&what, Duration::from_secs(60), || {
            (series(addr, q) > 0).then_some(())
        });
    }
    for v in dashboard["templating"]["list"].as_array().unwrap() {
        for s in selectors(&fill(v["definition"].as_str().unwrap_or_default())) {
            assert!(series(addr, &s) > 0, "variable {}: {s}", v["name"]);
        }
    }

    // A clean stop takes every target back.
    assert!(relay.terminate(Duration::from_secs(30)).is_some());
    assert!(launcher.terminate(Duration::from_secs(60)).is_some());
    let left: Vec<_> = std::fs::read_dir(&targets)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn the_readme_lists_every_dashboard_panel_with_its_promql() {
    let readme = std::fs::read_to_string(repo().join("README.md")).unwrap();
    let dashboard: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(repo().join("deploy/grafana/dashboards/apex.json")).unwrap(),
    )
    .unwrap();
    for p in dashboard["panels"].as_array().unwrap() {
        for t in p["targets"].as_array().into_iter().flatten() {
            let expr = t["expr"].as_str().unwrap().replace('|', "\\|");
            assert!(
                readme.contains(&format!("`{expr}`")),
                "{}: {expr}",
                p["title"]
            );
        }
    }
}
