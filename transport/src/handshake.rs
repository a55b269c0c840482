//! One TLS handshake tried before zenoh opens a client session to a `tls/` or `quic/`
//! endpoint. zenoh retries a failed handshake for as long as the session lives and says why
//! only in its log, so an actor given another run's CA, or a certificate the run's CA did not
//! issue, would wait for ever for a run that will never let it in. The handshake here is the
//! one zenoh makes (TLS 1.3, ring, the run's CA as the only root, the actor's certificate for
//! mutual TLS, the router's certificate checked against the endpoint's host; over TCP, or
//! inside QUIC with quinn and zenoh's ALPN protocols): a refusal is an error that names the
//! files, while an endpoint that does not answer yet is left to zenoh's retries.

use crate::{TlsFiles, TransportError};
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer, ServerName};
use rustls::{ClientConfig, ClientConnection, RootCertStore, StreamOwned};
use std::io::{ErrorKind, Read};
use std::net::{TcpStream, ToSocketAddrs};
use std::sync::Arc;
use std::time::Duration;

/// How long the TCP connect and each step of the handshake may take.
const STEP: Duration = Duration::from_secs(3);
/// How long to listen after the handshake for the router refusing this side's certificate:
/// in TLS 1.3 the client is done before the server has checked it, and a refusal is an alert.
const VERDICT: Duration = Duration::from_millis(500);

/// zenoh's QUIC ALPN protocols, as its QUIC link offers them (`zenoh-link-commons`,
/// `quic/utils.rs`): a router that shares none would refuse the handshake for that alone.
const QUIC_ALPN: [&[u8]; 5] = [b"zenoh-ms-mr", b"zenoh-ms", b"zenoh-mr", b"zenoh", b"hq-29"];

/// Makes the handshake with the router at `endpoint` (`tls/host:port` or `quic/host:port`):
/// [`TransportError::Tls`] if either side refused the other's certificate, `Ok` if it let
/// this side in or nothing answered (not up yet, unreachable: zenoh's retries wait for it).
pub(crate) fn check(endpoint: &str, tls: &TlsFiles) -> Result<(), TransportError> {
    let refused = |why: String| TransportError::Tls {
        endpoint: endpoint.to_string(),
        why,
        ca: tls.ca.clone(),
        cert: tls.cert.clone(),
    };
    let (quic, rest) = match endpoint.split_once('/') {
        Some(("tls", rest)) => (false, rest),
        Some(("quic", rest)) => (true, rest),
        _ => return Err(refused("not a tls/ or quic/ host:port endpoint".into())),
    };
    let address = rest.split(['?', '#']).next().unwrap_or_default();
    let (host, _) = address
        .rsplit_once(':')
        .ok_or_else(|| refused("the endpoint has no port".into()))?;
    let host = host.trim_matches(['[', ']']);
    let name = ServerName::try_from(host.to_string())
        .map_err(|e| refused(format!("{host} is not a host name: {e}")))?;
    let config = client_config(tls).map_err(refused)?;
    if quic {
        return check_quic(address, host, config).map_err(refused);
    }
    let Some(socket) = address
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.find_map(|a| TcpStream::connect_timeout(&a, STEP).ok()))
    else {
        return Ok(());
    };
    socket.set_read_timeout(Some(STEP)).ok();
    socket.set_write_timeout(Some(STEP)).ok();
    let conn = ClientConnection::new(Arc::new(config), name).map_err(|e| refused(e.to_string()))?;
    let mut stream = StreamOwned::new(conn, socket);
    while stream.conn.is_handshaking() {
        if let Err(e) = stream.conn.complete_io(&mut stream.sock) {
            return verdict(e).map_err(refused);
        }
    }
    stream.sock.set_read_timeout(Some(VERDICT)).ok();
    match stream.read(&mut [0u8; 64]) {
        Ok(_) => Ok(()),
        Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => Ok(()),
        Err(e) => verdict(e).map_err(refused),
    }
}

/// [`check`] inside QUIC: the router's refusal of this side's certificate comes as the close of
/// a connection whose handshake this side had completed.
fn check_quic(address: &str, host: &str, mut config: ClientConfig) -> Result<(), String> {
    let Some(addr) = address.to_socket_addrs().ok().and_then(|mut a| a.next()) else {
        return Ok(());
    };
    config.alpn_protocols = QUIC_ALPN.iter().map(|p| p.to_vec()).collect();
    let crypto =
        quinn::crypto::rustls::QuicClientConfig::try_from(config).map_err(|e| e.to_string())?;
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| format!("a runtime for the QUIC check: {e}"))?;
    runtime.block_on(async {
        let local = match addr {
            std::net::SocketAddr::V4(_) => "0.0.0.0:0",
            std::net::SocketAddr::V6(_) => "[::]:0",
        };
        let Ok(mut client) = quinn::Endpoint::client(local.parse().map_err(|e| format!("{e}"))?)
        else {
            return Ok(());
        };
        client.set_default_client_config(quinn::ClientConfig::new(Arc::new(crypto)));
        let connecting = client.connect(addr, host).map_err(|e| e.to_string())?;
        let conn = match tokio::time::timeout(STEP, connecting).await {
            Ok(Ok(conn)) => conn,
            Ok(Err(e)) => return quic_verdict(e),
            Err(_) => return Ok(()),
        };
        let verdict = match tokio::time::timeout(VERDICT, conn.closed()).await {
            Ok(e) => quic_verdict(e),
            Err(_) => Ok(()),
        };
        conn.close(0u32.into(), b"checked");
        verdict
    })
}

/// A failed QUIC step: a TLS alert (a certificate refused, by either side) is the answer;
/// anything else (a timeout, a reset) says only that the router did not finish, so `Ok`.
fn quic_verdict(e: quinn::ConnectionError) -> Result<(), String> {
    // QUIC carries TLS alerts as the transport error codes 0x100 + alert (RFC 9001, 4.8).
    let tls_alert = |code: quinn::TransportErrorCode| (0x100..0x200).contains(&u64::from(code));
    match e {
        // rustls' own words, as over TCP ("invalid peer certificate: …").
        quinn::ConnectionError::TransportError(t) if tls_alert(t.code) => Err(match t.reason {
            r if r.is_empty() => t.code.to_string(),
            r => r,
        }),
        quinn::ConnectionError::ConnectionClosed(c) if tls_alert(c.error_code) => {
            let alert = rustls::AlertDescription::from(u64::from(c.error_code) as u8);
            Err(format!("received fatal alert: {alert:?}"))
        }
        _ => Ok(()),
    }
}

/// A failed step: a TLS error (a certificate refused, by either side) is the answer; anything
/// else (a reset, a timeout) says only that the router did not finish, so `Ok`.
fn verdict(e: std::io::Error) -> Result<(), String> {
    match e
        .get_ref()
        .and_then(|inner| inner.downcast_ref::<rustls::Error>())
    {
        Some(tls) => Err(tls.to_string()),
        None => Ok(()),
    }
}

fn client_config(tls: &TlsFiles) -> Result<ClientConfig, String> {
    let pem = |what: &str, path: &std::path::Path, e: &dyn std::fmt::Display| {
        format!("{what} {}: {e}", path.display())
    };
    let mut roots = RootCertStore::empty();
    for cert in CertificateDer::pem_file_iter(&tls.ca).map_err(|e| pem("CA", &tls.ca, &e))? {
        let cert = cert.map_err(|e| pem("CA", &tls.ca, &e))?;
        roots.add(cert).map_err(|e| pem("CA", &tls.ca, &e))?;
    }
    let chain = CertificateDer::pem_file_iter(&tls.cert)
        .and_then(|certs| certs.collect::<Result<Vec<_>, _>>())
        .map_err(|e| pem("certificate", &tls.cert, &e))?;
    let key = PrivateKeyDer::from_pem_file(&tls.key).map_err(|e| pem("key", &tls.key, &e))?;
    // ring's provider, as zenoh's TLS link uses (rustls 0.23.48 deprecates it for lacking
    // post-quantum key exchange): the handshake must be the one zenoh will make.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    ClientConfig::builder_with_provider(Arc::new(provider))
        .with_protocol_versions(&[&rustls::version::TLS13])
        .map_err(|e| e.to_string())?
        .with_root_certificates(roots)
        .with_client_auth_cert(chain, key)
        .map_err(|e| pem("certificate and key", &tls.cert, &e))
}
