//! The certificates of a run's mutual TLS (`apex certs`): one CA per deployment, and a
//! certificate per host signed by it. A certificate's common name is its holder's identity:
//! the router gives each name its own key expressions ([`crate::acl`]), so no holder can act
//! as another. Keys are written with mode 0600, and nothing is overwritten.
//!
//! Two kinds, told apart by their extended key usage, so that neither can do the other's job:
//! - the **router's** (`--router`, the replay's host): TLS server and client, with the names
//!   actors connect to (`--host`, and `localhost`, `127.0.0.1` for the processes of its host);
//! - an **actor host's**: TLS client only, no names to serve under: it cannot pose as the router.
//!
//! Every certificate expires (`days`, default [`DAYS`]); the router closes a link when its peer's
//! certificate expires, and a renewed one (same name, new file) is used at the reconnection.
//!
//! A robot's key need not leave it: [`request`] writes `<name>.key` and a certificate signing
//! request `<name>.csr` on the robot, [`sign`] turns the request into `<name>.pem` where the CA
//! key is, and only the request and the certificate travel. The CA key is needed for signing
//! only: it may live on a machine other than the learner's.
//!
//! Files in a certificate directory: `ca.pem` (copy it to every host), `ca.key` (keep it on the
//! machine that signs), `<name>.pem` and `<name>.key` per host, `<name>.csr` while one waits.

use rcgen::{
    BasicConstraints, CertificateParams, CertificateSigningRequestParams, DnType, DnValue,
    ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair, KeyUsagePurpose, SanType,
};
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};
use time::{Duration, OffsetDateTime};

/// How long a certificate is valid: `365d` (the default), `12h`, `30m`, `90s`; from 10 s (a
/// short-lived certificate, renewed before it runs out) to ten years.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Validity(pub std::time::Duration);

impl Validity {
    pub const YEAR: Validity = Validity(std::time::Duration::from_secs(365 * 86_400));
}

impl std::str::FromStr for Validity {
    type Err = CertError;

    fn from_str(s: &str) -> Result<Self, CertError> {
        let bad = || CertError::BadValidity(s.to_string());
        let split = s.find(|c: char| !c.is_ascii_digit()).ok_or_else(bad)?;
        let (n, unit) = s.split_at(split);
        let n: u64 = n.parse().map_err(|_| bad())?;
        let secs = match unit {
            "d" => n.checked_mul(86_400),
            "h" => n.checked_mul(3_600),
            "m" => n.checked_mul(60),
            "s" => Some(n),
            _ => None,
        }
        .ok_or_else(bad)?;
        if !(10..=3650 * 86_400).contains(&secs) {
            return Err(bad());
        }
        Ok(Self(std::time::Duration::from_secs(secs)))
    }
}

impl std::fmt::Display for Validity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.0.as_secs() {
            s if s % 86_400 == 0 => write!(f, "{}d", s / 86_400),
            s if s % 3_600 == 0 => write!(f, "{}h", s / 3_600),
            s => write!(f, "{s}s"),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum CertError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} exists: certificates and keys are never overwritten (remove it first)")]
    Exists { path: String },
    #[error("{what}: {detail}")]
    Cert { what: String, detail: String },
    #[error("certificate name {0:?} must be 1-64 characters of A-Z, a-z, 0-9, '_', '-' or '.'")]
    BadName(String),
    #[error(
        "{path}: the certificate of {name} expired at {expired} (UTC): renew it (apex certs issue or request/sign)"
    )]
    Expired {
        path: String,
        name: String,
        expired: String,
    },
    #[error(
        "a certificate's validity is a number and a unit (d, h, m or s) from 10s to 3650d, not {0:?}"
    )]
    BadValidity(String),
}

fn cert_err(what: &str) -> impl FnOnce(rcgen::Error) -> CertError + '_ {
    move |e| CertError::Cert {
        what: what.to_string(),
        detail: e.to_string(),
    }
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CertError + '_ {
    move |source| CertError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The CA's parameters: the same every time, so a certificate signed later names the CA that
/// `ca.pem` holds (its subject, and its key's identifier from `ca.key`).
fn ca_params() -> Result<CertificateParams, CertError> {
    let mut p = CertificateParams::new(Vec::<String>::new()).map_err(cert_err("CA parameters"))?;
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name.push(DnType::CommonName, "apex run CA");
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    Ok(p)
}

/// Writes `bytes` to a new file `path` with `mode`; refuses to replace one.
fn create(path: &Path, bytes: &[u8], mode: u32) -> Result<(), CertError> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(mode)
        .open(path)
        .map_err(|e| match e.kind() {
            std::io::ErrorKind::AlreadyExists => CertError::Exists {
                path: path.display().to_string(),
            },
            _ => CertError::Io {
                path: path.display().to_string(),
                source: e,
            },
        })?;
    f.write_all(bytes).map_err(io(path))
}

/// Makes a new CA in `dir` (created if missing): `ca.pem`, `ca.key`.
pub fn init(dir: &Path) -> Result<PathBuf, CertError> {
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let key = KeyPair::generate().map_err(cert_err("CA key"))?;
    let cert = ca_params()?
        .self_signed(&key)
        .map_err(cert_err("CA certificate"))?;
    let (pem, key_path) = (dir.join("ca.pem"), dir.join("ca.key"));
    create(&key_path, key.serialize_pem().as_bytes(), 0o600)?;
    create(&pem, cert.pem().as_bytes(), 0o644)?;
    Ok(pem)
}

/// What a certificate is for.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Holder {
    /// The router (the replay's host), reached at these DNS names or IP addresses besides
    /// `localhost` and `127.0.0.1`.
    Router { hosts: Vec<String> },
    /// An actor host (or its weights relay): a TLS client only.
    Actor,
}

fn check_name(name: &str) -> Result<(), CertError> {
    let ok = (1..=64).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_-.".contains(&b));
    ok.then_some(())
        .ok_or_else(|| CertError::BadName(name.to_string()))
}

/// The parameters of `name`'s certificate for `holder`, valid from an hour ago (clocks differ)
/// until `valid` from now.
fn leaf_params(
    name: &str,
    holder: &Holder,
    valid: Validity,
) -> Result<CertificateParams, CertError> {
    check_name(name)?;
    let mut p = CertificateParams::new(Vec::<String>::new()).map_err(cert_err("parameters"))?;
    p.distinguished_name.push(DnType::CommonName, name);
    let now = OffsetDateTime::now_utc();
    p.not_before = now - Duration::hours(1);
    p.not_after =
        now + Duration::try_from(valid.0).map_err(|_| CertError::BadValidity(valid.to_string()))?;
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
    if let Holder::Router { hosts } = holder {
        p.extended_key_usages
            .push(ExtendedKeyUsagePurpose::ServerAuth);
        let mut sans: Vec<String> = vec!["localhost".into(), "127.0.0.1".into()];
        sans.extend(hosts.iter().cloned());
        sans.dedup();
        for s in &sans {
            p.subject_alt_names
                .push(match s.parse::<std::net::IpAddr>() {
                    Ok(ip) => SanType::IpAddress(ip),
                    Err(_) => {
                        SanType::DnsName(s.clone().try_into().map_err(cert_err("a host name"))?)
                    }
                });
        }
    }
    Ok(p)
}

/// The CA of `dir`, from its `ca.key`.
fn issuer(dir: &Path) -> Result<Issuer<'static, KeyPair>, CertError> {
    let ca_key_path = dir.join("ca.key");
    let ca_key_pem = std::fs::read_to_string(&ca_key_path).map_err(io(&ca_key_path))?;
    let ca_key = KeyPair::from_pem(&ca_key_pem).map_err(cert_err("ca.key"))?;
    Ok(Issuer::new(ca_params()?, ca_key))
}

/// Issues `<name>.pem` and `<name>.key` in `dir` for `holder`, signed by its CA, for `valid`.
pub fn issue(
    dir: &Path,
    name: &str,
    holder: &Holder,
    valid: Validity,
) -> Result<(PathBuf, PathBuf), CertError> {
    let params = leaf_params(name, holder, valid)?;
    let issuer = issuer(dir)?;
    let key = KeyPair::generate().map_err(cert_err("key"))?;
    let cert = params
        .signed_by(&key, &issuer)
        .map_err(cert_err("certificate"))?;
    let (pem, key_path) = (
        dir.join(format!("{name}.pem")),
        dir.join(format!("{name}.key")),
    );
    create(&key_path, key.serialize_pem().as_bytes(), 0o600)?;
    create(&pem, cert.pem().as_bytes(), 0o644)?;
    Ok((pem, key_path))
}

/// On an actor host: a new key `<name>.key` (0600, it stays here) and the request
/// `<name>.csr` for the CA's machine to [`sign`]. Returns the request's path.
pub fn request(dir: &Path, name: &str) -> Result<PathBuf, CertError> {
    check_name(name)?;
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut p = CertificateParams::new(Vec::<String>::new()).map_err(cert_err("parameters"))?;
    p.distinguished_name.push(DnType::CommonName, name);
    let key = KeyPair::generate().map_err(cert_err("key"))?;
    let csr = p
        .serialize_request(&key)
        .and_then(|c| c.pem())
        .map_err(cert_err("certificate signing request"))?;
    let (csr_path, key_path) = (
        dir.join(format!("{name}.csr")),
        dir.join(format!("{name}.key")),
    );
    create(&key_path, key.serialize_pem().as_bytes(), 0o600)?;
    create(&csr_path, csr.as_bytes(), 0o644)?;
    Ok(csr_path)
}

/// On the CA's machine: signs the request at `csr` (from [`request`]) with `dir`'s CA as an
/// actor host's certificate for `valid`, whatever the request asked for, and writes
/// `<name>.pem` in `dir`; with `renew`, in place of the one there (whole: a reader sees the
/// old file or the new one). The request's signature proves its sender holds the key.
pub fn sign(
    dir: &Path,
    csr: &Path,
    valid: Validity,
    renew: bool,
) -> Result<(String, PathBuf), CertError> {
    let text = std::fs::read_to_string(csr).map_err(io(csr))?;
    let asked = CertificateSigningRequestParams::from_pem(&text)
        .map_err(cert_err(&csr.display().to_string()))?;
    let name = common_name_of(&asked.params).ok_or_else(|| CertError::Cert {
        what: csr.display().to_string(),
        detail: "the request names no common name".into(),
    })?;
    let params = leaf_params(&name, &Holder::Actor, valid)?;
    let cert = params
        .signed_by(&asked.public_key, &issuer(dir)?)
        .map_err(cert_err("certificate"))?;
    let pem = dir.join(format!("{name}.pem"));
    match renew {
        true => apex_proto::write_atomic(&pem, cert.pem()).map_err(io(&pem))?,
        false => create(&pem, cert.pem().as_bytes(), 0o644)?,
    }
    Ok((name, pem))
}

fn common_name_of(p: &CertificateParams) -> Option<String> {
    match p.distinguished_name.get(&DnType::CommonName)? {
        DnValue::Utf8String(s) => Some(s.clone()),
        DnValue::PrintableString(s) => Some(s.as_str().to_string()),
        DnValue::Ia5String(s) => Some(s.as_str().to_string()),
        _ => None,
    }
}

/// The common name of the certificate at `pem`, checked: a name apex could have issued, and
/// not expired.
pub fn common_name(pem: &Path) -> Result<String, CertError> {
    let text = std::fs::read(pem).map_err(io(pem))?;
    let what = pem.display().to_string();
    let bad = |detail: String| CertError::Cert {
        what: what.clone(),
        detail,
    };
    let (_, block) =
        x509_parser::pem::parse_x509_pem(&text).map_err(|e| bad(format!("not PEM: {e}")))?;
    let cert = block
        .parse_x509()
        .map_err(|e| bad(format!("not a certificate: {e}")))?;
    let name = cert
        .subject()
        .iter_common_name()
        .next()
        .and_then(|n| n.as_str().ok())
        .ok_or_else(|| bad("the certificate names no common name".into()))?
        .to_string();
    check_name(&name)?;
    let not_after = cert.validity().not_after.to_datetime();
    if not_after <= OffsetDateTime::now_utc() {
        return Err(CertError::Expired {
            path: what,
            name,
            expired: not_after.to_string(),
        });
    }
    Ok(name)
}

/// The names of the certificates in `dir` (every `*.pem` but `ca.pem`), sorted; a file that is
/// no certificate apex issued, or has expired, is left out with a warning.
pub fn names_in(dir: &Path) -> Result<Vec<String>, CertError> {
    let mut names = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let path = entry.map_err(io(dir))?.path();
        if path.extension().is_none_or(|e| e != "pem")
            || path.file_name() == Some("ca.pem".as_ref())
        {
            continue;
        }
        match common_name(&path) {
            Ok(name) => names.push(name),
            Err(e) => tracing::warn!(error = %e, "a certificate left out of the run's fleet"),
        }
    }
    names.sort();
    names.dedup();
    Ok(names)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn issues_under_one_ca_with_private_keys_and_never_overwrites() {
        let dir = tempfile::tempdir().unwrap();
        let ca = init(dir.path()).unwrap();
        assert!(
            std::fs::read_to_string(&ca)
                .unwrap()
                .contains("BEGIN CERTIFICATE")
        );
        let (pem, key) = issue(dir.path(), "robot-1", &Holder::Actor, Validity::YEAR).unwrap();
        assert_eq!(common_name(&pem).unwrap(), "robot-1");
        for k in [key, dir.path().join("ca.key")] {
            let mode = std::fs::metadata(&k).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}", k.display());
        }
        assert!(matches!(init(dir.path()), Err(CertError::Exists { .. })));
        assert!(matches!(
            issue(dir.path(), "robot-1", &Holder::Actor, Validity::YEAR),
            Err(CertError::Exists { .. })
        ));
        assert!(matches!(
            issue(dir.path(), "a/b", &Holder::Actor, Validity::YEAR),
            Err(CertError::BadName(_))
        ));
        assert!(matches!(
            "0d".parse::<Validity>(),
            Err(CertError::BadValidity(_))
        ));
        let none = tempfile::tempdir().unwrap();
        assert!(
            issue(none.path(), "x", &Holder::Actor, Validity::YEAR)
                .unwrap_err()
                .to_string()
                .contains("ca.key")
        );
    }

    #[test]
    fn an_actor_certificate_is_a_client_for_a_year_and_only_the_router_serves_names() {
        let dir = tempfile::tempdir().unwrap();
        init(dir.path()).unwrap();
        let router = Holder::Router {
            hosts: vec!["10.0.0.5".into(), "learner.lab".into()],
        };
        let (r, _) = issue(dir.path(), "learner", &router, "30d".parse().unwrap()).unwrap();
        let (a, _) = issue(dir.path(), "robot-1", &Holder::Actor, Validity::YEAR).unwrap();
        let (r, a) = (std::fs::read(r).unwrap(), std::fs::read(a).unwrap());
        let (r, a) = (
            x509_parser::pem::parse_x509_pem(&r).unwrap().1,
            x509_parser::pem::parse_x509_pem(&a).unwrap().1,
        );
        let (r, a) = (r.parse_x509().unwrap(), a.parse_x509().unwrap());
        let eku = |c: &x509_parser::certificate::X509Certificate| {
            let e = c.extended_key_usage().unwrap().unwrap().value;
            (e.client_auth, e.server_auth)
        };
        assert_eq!((eku(&a), eku(&r)), ((true, false), (true, true)));
        assert!(a.subject_alternative_name().unwrap().is_none());
        let sans = r.subject_alternative_name().unwrap().unwrap();
        assert_eq!(sans.value.general_names.len(), 4, "{sans:?}");
        let days = |c: &x509_parser::certificate::X509Certificate| {
            (c.validity().not_after.to_datetime() - OffsetDateTime::now_utc()).whole_days()
        };
        assert_eq!((days(&a), days(&r)), (364, 29));
        assert_eq!(
            names_in(dir.path()).unwrap(),
            ["learner".to_string(), "robot-1".to_string()]
        );
    }

    #[test]
    fn an_expired_certificate_is_refused_with_its_date() {
        let dir = tempfile::tempdir().unwrap();
        init(dir.path()).unwrap();
        let mut p = leaf_params("robot-9", &Holder::Actor, Validity::YEAR).unwrap();
        p.not_before = OffsetDateTime::now_utc() - Duration::days(3);
        p.not_after = OffsetDateTime::now_utc() - Duration::days(1);
        let key = KeyPair::generate().unwrap();
        let cert = p.signed_by(&key, &issuer(dir.path()).unwrap()).unwrap();
        let pem = dir.path().join("robot-9.pem");
        std::fs::write(&pem, cert.pem()).unwrap();
        let e = common_name(&pem).unwrap_err();
        assert!(matches!(e, CertError::Expired { .. }), "{e}");
        assert!(e.to_string().contains("robot-9 expired at"), "{e}");
        // Left out of the fleet, with the others kept.
        issue(dir.path(), "robot-1", &Holder::Actor, Validity::YEAR).unwrap();
        assert_eq!(names_in(dir.path()).unwrap(), ["robot-1".to_string()]);
    }

    #[test]
    fn a_request_signed_elsewhere_keeps_the_key_on_the_robot() {
        let (ca, robot) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        init(ca.path()).unwrap();
        let csr = request(robot.path(), "robot-7").unwrap();
        assert!(robot.path().join("robot-7.key").exists());
        let copied = ca.path().join("robot-7.csr");
        std::fs::copy(&csr, &copied).unwrap();
        let week = "7d".parse().unwrap();
        let (name, pem) = sign(ca.path(), &copied, week, false).unwrap();
        assert_eq!(name, "robot-7");
        assert!(!ca.path().join("robot-7.key").exists());
        assert_eq!(common_name(&pem).unwrap(), "robot-7");
        // Signed again: refused rather than overwritten, unless renewed.
        assert!(matches!(
            sign(ca.path(), &copied, week, false),
            Err(CertError::Exists { .. })
        ));
        sign(ca.path(), &copied, "90s".parse().unwrap(), true).unwrap();
        std::fs::write(&copied, "not a request").unwrap();
        assert!(sign(ca.path(), &copied, week, true).is_err());
        let v = |s: &str| s.parse::<Validity>().map(|v| v.0.as_secs());
        assert_eq!((v("12h").unwrap(), v("90s").unwrap()), (43_200, 90));
        for bad in ["9s", "3651d", "5y", "d", ""] {
            assert!(v(bad).is_err(), "{bad}");
        }
        assert_eq!(Validity::YEAR.to_string(), "365d");
    }
}
