//! The certificates of a run's mutual TLS (`apex certs`): one CA per deployment, and a
//! certificate per host signed by it. The learner's host needs one naming the addresses actors
//! connect to; each remote actor needs its own (its common name is its identity in the
//! replay's logs). Keys are written with mode 0600, and nothing is overwritten.
//!
//! Files in the certificate directory: `ca.pem` (copy it to every host), `ca.key` (keep it
//! on the machine that issues certificates), `<name>.pem` and `<name>.key` per host.

use rcgen::{
    BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair, KeyUsagePurpose, SanType,
};
use std::io::Write;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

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

/// Issues `<name>.pem` and `<name>.key` in `dir`, signed by its CA, for common name `name`
/// and the subject alternative names `hosts` (DNS names or IP addresses a peer connects to;
/// `localhost` and `127.0.0.1` are always added, for the learner on the replay's host).
pub fn issue(dir: &Path, name: &str, hosts: &[String]) -> Result<(PathBuf, PathBuf), CertError> {
    let ok = (1..=64).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_-.".contains(&b));
    if !ok {
        return Err(CertError::BadName(name.to_string()));
    }
    let ca_key_path = dir.join("ca.key");
    let ca_key_pem = std::fs::read_to_string(&ca_key_path).map_err(io(&ca_key_path))?;
    let ca_key = KeyPair::from_pem(&ca_key_pem).map_err(cert_err("ca.key"))?;
    let issuer = Issuer::new(ca_params()?, ca_key);
    let mut sans: Vec<String> = vec![name.into(), "localhost".into(), "127.0.0.1".into()];
    sans.extend(hosts.iter().cloned());
    sans.dedup();
    let mut p = CertificateParams::new(Vec::<String>::new()).map_err(cert_err("parameters"))?;
    p.distinguished_name.push(DnType::CommonName, name);
    for s in &sans {
        p.subject_alt_names
            .push(match s.parse::<std::net::IpAddr>() {
                Ok(ip) => SanType::IpAddress(ip),
                Err(_) => SanType::DnsName(s.clone().try_into().map_err(cert_err("a host name"))?),
            });
    }
    let key = KeyPair::generate().map_err(cert_err("key"))?;
    let cert = p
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
        let (pem, key) = issue(dir.path(), "robot-1", &["10.0.0.5".into()]).unwrap();
        assert!(pem.exists());
        for k in [key, dir.path().join("ca.key")] {
            let mode = std::fs::metadata(&k).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}", k.display());
        }
        assert!(matches!(init(dir.path()), Err(CertError::Exists { .. })));
        assert!(matches!(
            issue(dir.path(), "robot-1", &[]),
            Err(CertError::Exists { .. })
        ));
        assert!(matches!(
            issue(dir.path(), "a/b", &[]),
            Err(CertError::BadName(_))
        ));
        let none = tempfile::tempdir().unwrap();
        assert!(
            issue(none.path(), "x", &[])
                .unwrap_err()
                .to_string()
                .contains("ca.key")
        );
    }
}
