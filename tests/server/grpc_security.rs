//! Authentication, ownership, TLS and mTLS, and the metrics endpoint, against a real in-process
//! server on 127.0.0.1. Certificates are generated here (rcgen), never committed.

use std::time::Duration;

use tonic::Code;
use torqued::client::{preset_request, Client, ClientConfig, ClientTls, Reply};
use torqued::server::{self, auth::Tokens, ServeOptions};
use torqued::telemetry::Metrics;

const TOKEN_A: &str = "token-of-lab-a-0123456789";
const TOKEN_B: &str = "token-of-lab-b-0123456789";

fn tokens() -> Tokens {
    Tokens::new(vec![
        ("lab-a".into(), TOKEN_A.into()),
        ("lab-b".into(), TOKEN_B.into()),
    ])
    .unwrap()
}

/// Starts a server with these options; returns its address (it runs until the test ends).
async fn serve(options: ServeOptions) -> std::net::SocketAddr {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    tokio::spawn(server::serve_on(listener, options, std::future::pending()));
    addr
}

async fn client(addr: std::net::SocketAddr, token: Option<&str>) -> Client {
    let mut cfg = ClientConfig::plaintext(format!("http://{addr}"));
    cfg.token = token.map(str::to_string);
    Client::connect(&cfg).await.unwrap()
}

#[tokio::test]
async fn tokens_are_required_and_sessions_belong_to_their_principal() {
    let metrics = std::sync::Arc::new(Metrics::default());
    let addr = serve(ServeOptions {
        tokens: Some(tokens()),
        limits: server::Limits {
            max_sessions: 8,
            max_sessions_per_principal: 2,
            ..Default::default()
        },
        metrics: metrics.clone(),
        ..Default::default()
    })
    .await;
    for token in [None, Some("token-of-nobody-0123456789")] {
        let err = client(addr, token)
            .await
            .create_session(preset_request("paper-sim"))
            .await
            .unwrap_err();
        assert_eq!(err.code(), Code::Unauthenticated, "{token:?}: {err}");
    }
    assert_eq!(metrics.errors(Code::Unauthenticated), 2);
    let mut a = client(addr, Some(TOKEN_A)).await;
    let mut b = client(addr, Some(TOKEN_B)).await;
    let id = a
        .create_session(preset_request("paper-sim"))
        .await
        .unwrap()
        .session
        .unwrap()
        .id;
    // Another principal can neither see, attach nor close it...
    assert_eq!(
        b.get_session(&id).await.unwrap_err().code(),
        Code::PermissionDenied
    );
    assert_eq!(
        b.close_session(&id).await.unwrap_err().code(),
        Code::PermissionDenied
    );
    match b.open(&id).await {
        Err(torqued::client::ClientError::Status(s)) => {
            assert_eq!(s.code(), Code::PermissionDenied)
        }
        Err(e) => panic!("expected PERMISSION_DENIED, got {e}"),
        Ok(_) => panic!("another principal attached"),
    }
    // Nor by naming it in a ControlBatch attach beside a session of its own: refused, the
    // index named, and its own session not taken either.
    let own = b
        .create_session(preset_request("paper-sim"))
        .await
        .unwrap()
        .session
        .unwrap()
        .id;
    match b.open_batch(&[own.clone(), id.clone()]).await {
        Err(torqued::client::ClientError::Status(s)) => {
            assert_eq!(s.code(), Code::PermissionDenied, "{s}");
            assert!(s.message().starts_with("attach.session_ids[1]"), "{s}");
        }
        Err(e) => panic!("expected PERMISSION_DENIED, got {e}"),
        Ok(_) => panic!("another principal attached in a batch"),
    }
    drop(b.open(&own).await.unwrap());
    b.close_session(&own).await.unwrap();
    assert!(b.list_sessions().await.unwrap().is_empty());
    // ...and its attempts changed nothing for the owner.
    assert_eq!(a.list_sessions().await.unwrap().len(), 1);
    let mut stream = a.open(&id).await.unwrap();
    let Reply::Torque(t) = stream.step(0, 0.0, &[0.0; 4], &[0.0; 4]).await.unwrap() else {
        panic!("rejected");
    };
    assert_eq!(t.tau_nm.len(), 4);
    // The per-principal quota: a has room for one more, b still for two.
    a.create_session(preset_request("paper-sim")).await.unwrap();
    let err = a
        .create_session(preset_request("paper-sim"))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    b.create_session(preset_request("paper-sim")).await.unwrap();
    // Health needs no token (load balancers and orchestrators probe it).
    let channel = tonic::transport::Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap();
    let status = tonic_health::pb::health_client::HealthClient::new(channel)
        .check(tonic_health::pb::HealthCheckRequest {
            service: "torqued.v1.ControlService".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
}

/// A CA, and PEM certificates it signs.
struct Pki {
    ca_pem: String,
    issuer: rcgen::Issuer<'static, rcgen::KeyPair>,
}

impl Pki {
    fn new() -> Self {
        let mut params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
        params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, "torqued test CA");
        let key = rcgen::KeyPair::generate().unwrap();
        let ca_pem = params.self_signed(&key).unwrap().pem();
        Self {
            ca_pem,
            issuer: rcgen::Issuer::new(params, key),
        }
    }

    /// (certificate, key) for `name`, as a server (`server = true`) or a client.
    fn leaf(&self, name: &str, server: bool) -> (String, String) {
        let mut params = rcgen::CertificateParams::new(vec![name.to_string()]).unwrap();
        params
            .distinguished_name
            .push(rcgen::DnType::CommonName, name);
        params.extended_key_usages.push(if server {
            rcgen::ExtendedKeyUsagePurpose::ServerAuth
        } else {
            rcgen::ExtendedKeyUsagePurpose::ClientAuth
        });
        let key = rcgen::KeyPair::generate().unwrap();
        let cert = params.signed_by(&key, &self.issuer).unwrap();
        (cert.pem(), key.serialize_pem())
    }
}

fn server_tls(pki: &Pki, client_ca: Option<&Pki>) -> tonic::transport::ServerTlsConfig {
    let (cert, key) = pki.leaf("localhost", true);
    let mut tls = tonic::transport::ServerTlsConfig::new()
        .identity(tonic::transport::Identity::from_pem(cert, key));
    if let Some(ca) = client_ca {
        tls = tls.client_ca_root(tonic::transport::Certificate::from_pem(&ca.ca_pem));
    }
    tls
}

async fn tls_client(
    addr: std::net::SocketAddr,
    ca: &Pki,
    identity: Option<(String, String)>,
) -> Result<(), String> {
    let cfg = ClientConfig::plaintext(format!("https://{addr}")).with_tls(ClientTls {
        ca_pem: ca.ca_pem.clone().into_bytes(),
        domain: "localhost".into(),
        identity_pem: identity.map(|(c, k)| (c.into_bytes(), k.into_bytes())),
    });
    // A refused handshake shows either at connect or at the first call.
    let mut c = Client::connect(&cfg).await.map_err(|e| e.to_string())?;
    let echo = tokio::time::timeout(
        Duration::from_secs(20),
        c.raw().echo(torqued::wire::proto::v1::EchoRequest {
            payload: b"tls".to_vec(),
        }),
    )
    .await
    .map_err(|_| "timed out".to_string())?;
    echo.map(|r| assert_eq!(r.into_inner().payload, b"tls"))
        .map_err(|e| e.to_string())
}

#[tokio::test]
async fn tls_serves_clients_that_trust_its_ca_and_refuses_plaintext() {
    let pki = Pki::new();
    let addr = serve(ServeOptions {
        tls: Some(server_tls(&pki, None)),
        ..Default::default()
    })
    .await;
    tls_client(addr, &pki, None).await.unwrap();
    // A client trusting another CA refuses the server.
    assert!(tls_client(addr, &Pki::new(), None).await.is_err());
    // A plaintext client gets nowhere.
    let plain = Client::connect(&ClientConfig::plaintext(format!("http://{addr}"))).await;
    if let Ok(mut c) = plain {
        let r = tokio::time::timeout(
            Duration::from_secs(20),
            c.raw()
                .echo(torqued::wire::proto::v1::EchoRequest::default()),
        )
        .await;
        assert!(!matches!(r, Ok(Ok(_))), "plaintext call answered over TLS");
    }
}

#[tokio::test]
async fn mtls_needs_a_client_certificate_from_the_client_ca() {
    let server_pki = Pki::new();
    let client_pki = Pki::new();
    let addr = serve(ServeOptions {
        tls: Some(server_tls(&server_pki, Some(&client_pki))),
        ..Default::default()
    })
    .await;
    tls_client(
        addr,
        &server_pki,
        Some(client_pki.leaf("arm1-agent", false)),
    )
    .await
    .unwrap();
    assert!(
        tls_client(addr, &server_pki, None).await.is_err(),
        "no client certificate"
    );
    let stranger = Pki::new();
    assert!(
        tls_client(addr, &server_pki, Some(stranger.leaf("stranger", false)))
            .await
            .is_err(),
        "a client certificate from another CA"
    );
}

async fn scrape(addr: std::net::SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut conn = tokio::net::TcpStream::connect(addr).await.unwrap();
    conn.write_all(
        format!("GET {path} HTTP/1.1\r\nhost: x\r\nconnection: close\r\n\r\n").as_bytes(),
    )
    .await
    .unwrap();
    let mut out = String::new();
    tokio::time::timeout(Duration::from_secs(20), conn.read_to_string(&mut out))
        .await
        .unwrap()
        .unwrap();
    out
}

#[tokio::test]
async fn metrics_count_samples_rejections_and_errors() {
    let (metrics_listener, metrics_addr) =
        server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let addr = serve(ServeOptions {
        metrics_listener: Some(metrics_listener),
        ..Default::default()
    })
    .await;
    let mut c = client(addr, None).await;
    let id = c
        .create_session(preset_request("paper-sim"))
        .await
        .unwrap()
        .session
        .unwrap()
        .id;
    let mut stream = c.open(&id).await.unwrap();
    for k in 0..10u64 {
        let r = stream
            .step(k, k as f64 * 1e-3, &[0.1; 4], &[0.0; 4])
            .await
            .unwrap();
        assert!(matches!(r, Reply::Torque(_)));
    }
    let r = stream.step(10, 0.0, &[0.1; 4], &[0.0; 4]).await.unwrap();
    assert!(matches!(r, Reply::Rejected(_)), "time went backwards");
    assert_eq!(
        c.get_session("nope").await.unwrap_err().code(),
        Code::NotFound
    );
    let text = scrape(metrics_addr, "/metrics").await;
    assert!(text.starts_with("HTTP/1.1 200 OK\r\n"), "{text}");
    for line in [
        "torqued_sessions 1\n",
        "torqued_streams_attached 1\n",
        "torqued_samples_total 10\n",
        "torqued_samples_rejected_total 1\n",
        "torqued_errors_total{code=\"NOT_FOUND\"} 1\n",
        "torqued_step_seconds_count 11\n",
    ] {
        assert!(text.contains(line), "{line:?} missing from\n{text}");
    }
    assert!(scrape(metrics_addr, "/other")
        .await
        .starts_with("HTTP/1.1 404"));
}

/// Every service's errors are counted, not only ControlService's: an ExperimentService call
/// refused by the handler, an AgentService stream refused at its first message, and a call
/// refused by the token interceptor.
#[tokio::test]
async fn errors_of_every_service_are_counted_once() {
    use torqued::wire::proto::v1 as pb;
    let metrics = std::sync::Arc::new(Metrics::default());
    let addr = serve(ServeOptions {
        tokens: Some(tokens()),
        metrics: metrics.clone(),
        ..Default::default()
    })
    .await;
    let mut cfg = ClientConfig::plaintext(format!("http://{addr}"));
    cfg.token = Some(TOKEN_A.to_string());
    // No experiment store on this server: FAILED_PRECONDITION from the handler.
    let mut experiments = torqued::client::experiments(&cfg).await.unwrap();
    let err = experiments
        .get(pb::GetExperimentRequest {
            experiment_id: "exp-0".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err}");
    assert_eq!(metrics.errors(Code::FailedPrecondition), 1);
    // AgentService: the same refusal, for a stream.
    let mut agents = torqued::client::agents(&cfg).await.unwrap();
    let err = agents
        .register(futures_util::stream::pending::<pb::AgentMessage>())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err}");
    assert_eq!(metrics.errors(Code::FailedPrecondition), 2);
    // A bad token on the experiment service: the interceptor's refusal, counted once.
    cfg.token = Some("token-of-nobody-0123456789".into());
    let mut experiments = torqued::client::experiments(&cfg).await.unwrap();
    let err = experiments
        .list(pb::ListExperimentsRequest::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated, "{err}");
    assert_eq!(metrics.errors(Code::Unauthenticated), 1);
    assert_eq!(metrics.errors(Code::Internal), 0);
}

/// Serving and connecting over a Unix domain socket (a server and an agent on one host): the
/// socket's mode is 0660, and a session runs over it as over TCP. Before, `unix:` was no address.
#[tokio::test]
async fn a_session_runs_over_a_unix_socket_whose_permissions_are_the_access_control() {
    use std::os::unix::fs::PermissionsExt;
    use torqued::server::listener::ListenAddr;
    let dir = std::env::temp_dir().join(format!("torqued-uds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("torqued.sock");
    let listen: ListenAddr = format!("unix:{}", path.display()).parse().unwrap();
    let (listener, shown) = listen.bind().await.unwrap();
    assert_eq!(shown, format!("unix:{}", path.display()));
    let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
    assert_eq!(mode, 0o660);
    tokio::spawn(server::serve_on(
        listener,
        ServeOptions::default(),
        std::future::pending(),
    ));
    let mut c = Client::connect(&ClientConfig::plaintext(shown.clone()))
        .await
        .unwrap();
    let id = c
        .create_session(preset_request("paper-sim"))
        .await
        .unwrap()
        .session
        .unwrap()
        .id;
    let mut stream = c.open(&id).await.unwrap();
    let Reply::Torque(t) = stream
        .step(0, 0.0, &[0.1, 0.0, 0.0, 0.0], &[0.0; 4])
        .await
        .unwrap()
    else {
        panic!("no torque over the Unix socket");
    };
    assert_eq!(t.tau_nm.len(), 4);
    // A stale socket file is replaced on the next bind; any other file is refused.
    drop(stream);
    let plain = dir.join("not-a-socket");
    std::fs::write(&plain, "x").unwrap();
    let refused: ListenAddr = format!("unix:{}", plain.display()).parse().unwrap();
    assert!(refused.bind().await.is_err());
    let _ = std::fs::remove_dir_all(&dir);
}
