use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Limits of the shared-memory services of a run. Every process of the run must use the same
/// values: iceoryx2 refuses to open a service with limits other than those it was created with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TransportConfig {
    /// Most actor processes that may publish transitions at once (restarts included: a dead
    /// actor's port is reclaimed when its node is cleaned up).
    pub max_actors: usize,
    /// Transition batches the replay's queue holds per actor before the actor waits for it.
    pub transition_queue: usize,
    /// Sampled minibatches that may be in flight to the learner (its prefetch depth).
    pub sample_queue: usize,
    /// Priority updates the replay's queue holds before the learner waits for it.
    pub priority_queue: usize,
    /// zenoh endpoints (`tcp/HOST:PORT`) the replay listens on for actors on other hosts;
    /// empty (the default): the run stays on this host.
    pub listen: Vec<String>,
    /// The run's id on every carrier, what remote actors pass as `--run-id` (1–64 of
    /// `[A-Za-z0-9_-]`); default: the run directory's name and the launcher's pid, new at
    /// every start. Set it for actors that are started before the run, or kept across resumes.
    pub run_id: Option<String>,
    /// Mutual TLS for `tls/` endpoints (`apex certs` makes the files): required for them.
    pub tls: Option<TlsFiles>,
    /// A zenoh config file (JSON5) for this process's zenoh session, for what apex leaves at
    /// zenoh's defaults (buffer sizes, lease); apex's own settings (mode, endpoints, scouting
    /// off) are applied on top. See `deploy/zenoh/learner.json5`.
    pub zenoh_config: Option<PathBuf>,
    /// The names (certificates' common names) that may act in this run over TLS: each gets
    /// its own key expressions and access-control subject, so no certificate can act as
    /// another. Empty (the default): the name of every certificate beside `tls.ca` (where
    /// `apex certs issue` and `apex certs sign` write them), read when the replay starts.
    pub fleet: Vec<String>,
    /// The largest message the router takes from another host, set by the replay from its run
    /// (its largest transition batch); not a config key. `None`: zenoh's 1 GiB.
    #[serde(skip)]
    pub largest_message: Option<usize>,
    /// Allow plaintext `tcp/` endpoints on addresses other than loopback (logged as a warning
    /// on every start): anyone on that network could join the run or read its weights.
    pub insecure: bool,
}

impl Default for TransportConfig {
    fn default() -> Self {
        Self {
            max_actors: 16,
            transition_queue: 64,
            sample_queue: 8,
            priority_queue: 64,
            listen: Vec::new(),
            run_id: None,
            zenoh_config: None,
            tls: None,
            fleet: Vec::new(),
            largest_message: None,
            insecure: false,
        }
    }
}

/// The files of one host's side of mutual TLS: the run's CA certificate, and this host's
/// certificate and key signed by it (`apex certs issue NAME`). Peers whose certificate another
/// CA signed, or that have none, are refused at the handshake.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    pub ca: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
}

/// Whether a zenoh endpoint runs TLS and so needs [`TlsFiles`]: `tls/` (over TCP) and
/// `quic/`.
pub fn secured(endpoint: &str) -> bool {
    endpoint.starts_with("tls/") || endpoint.starts_with("quic/")
}

impl TransportConfig {
    /// Refuses a bad `run_id`, and an endpoint apex cannot serve safely, naming it: plaintext
    /// beyond loopback without `insecure`, `tls/` or `quic/` without `tls` files, any other
    /// protocol. The error is the config key at fault and why.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        if let Some(id) = &self.run_id {
            apex_proto::RunId::new(id).map_err(|e| ("transport.run_id", e.to_string()))?;
        }
        if let Some(t) = &self.tls {
            for f in [&t.ca, &t.cert, &t.key] {
                if !f.is_file() {
                    return Err((
                        "transport.tls",
                        format!("{} is not a readable file", f.display()),
                    ));
                }
            }
        }
        for e in &self.listen {
            self.check_endpoint(e)
                .map_err(|why| ("transport.listen", why))?;
        }
        Ok(())
    }

    /// Refuses an endpoint to connect to (an actor's `--connect`) as [`Self::validate`]
    /// refuses one to listen on.
    pub fn validate_connect(&self, connect: &[String]) -> Result<(), String> {
        connect.iter().try_for_each(|e| self.check_endpoint(e))
    }

    fn check_endpoint(&self, e: &str) -> Result<(), String> {
        if secured(e) {
            if self.tls.is_none() {
                return Err(format!(
                    "endpoint {e:?} needs [transport.tls] ca, cert and key (apex certs init, apex certs issue)"
                ));
            }
            return Ok(());
        }
        let Some(addr) = e.strip_prefix("tcp/") else {
            return Err(format!(
                "endpoint {e:?}: only tcp/HOST:PORT, tls/HOST:PORT and quic/HOST:PORT endpoints are supported"
            ));
        };
        let host = addr.rsplit_once(':').map_or(addr, |(h, _)| h);
        let loopback =
            matches!(host, "127.0.0.1" | "localhost" | "[::1]") || host.starts_with("127.");
        if !loopback && !self.insecure {
            return Err(format!(
                "endpoint {e:?} is plaintext beyond loopback: anyone on that network could join the run or pose as it; set transport.insecure = true (--insecure) to allow it"
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plaintext_beyond_loopback_needs_insecure_and_tls_needs_its_files() {
        let cfg = |listen: &str, insecure| TransportConfig {
            listen: vec![listen.into()],
            insecure,
            ..Default::default()
        };
        assert!(cfg("tcp/127.0.0.1:7447", false).validate().is_ok());
        let (key, err) = cfg("tcp/0.0.0.0:7447", false).validate().unwrap_err();
        assert!(
            key == "transport.listen" && err.contains("insecure"),
            "{err}"
        );
        assert!(cfg("tcp/0.0.0.0:7447", true).validate().is_ok());
        let (_, err) = cfg("tls/0.0.0.0:7447", true).validate().unwrap_err();
        assert!(err.contains("apex certs"), "{err}");
        assert!(cfg("udp/0.0.0.0:7447", true).validate().is_err());
        // An actor's endpoint to connect to is held to the same rules.
        let plain = cfg("tcp/127.0.0.1:7447", false);
        let err = plain
            .validate_connect(&["tcp/192.168.1.10:7447".into()])
            .unwrap_err();
        assert!(err.contains("--insecure"), "{err}");
        assert!(
            plain
                .validate_connect(&["tcp/127.0.0.1:7447".into()])
                .is_ok()
        );
        let insecure = cfg("tcp/127.0.0.1:7447", true);
        assert!(
            insecure
                .validate_connect(&["tcp/192.168.1.10:7447".into()])
                .is_ok()
        );
        assert!(
            plain
                .validate_connect(&["tls/192.168.1.10:7447".into()])
                .is_err()
        );
        let bad_id = TransportConfig {
            run_id: Some("a b".into()),
            ..Default::default()
        };
        assert_eq!(bad_id.validate().unwrap_err().0, "transport.run_id");
    }
}
