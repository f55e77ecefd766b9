//! A typed Rust client of `torqued.v1.ControlService`: connect (plaintext, TLS or mTLS, with or
//! without a bearer token), manage sessions, and drive one over a Control stream (or several over
//! one ControlBatch stream: [`Client::open_batch`]). `torqued
//! loadgen`, the edge agent's link (`agent::link`) and the tests use it.
//!
//! ```no_run
//! use torqued::client::{preset_request, Client, ClientConfig, Reply};
//!
//! async fn demo() -> Result<(), Box<dyn std::error::Error>> {
//!     let cfg = ClientConfig::plaintext("http://127.0.0.1:50051"); // .with_token(..), .with_tls(..)
//!     let mut client = Client::connect(&cfg).await?;
//!     let id = client.create_session(preset_request("paper-sim")).await?.session.unwrap().id;
//!     let mut stream = client.open(&id).await?;
//!     if let Reply::Torque(t) = stream.step(0, 0.0, &[0.0; 4], &[0.0; 4]).await? {
//!         println!("{:?} N·m, apply before t = {} s", t.tau_nm, t.deadline_s);
//!     }
//!     Ok(())
//! }
//! ```

mod batch;
pub mod frames;

pub use batch::{BatchSender, BatchStream};

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Request, Status, Streaming};

use crate::wire::proto::v1 as pb;
use crate::wire::proto::v1::control_service_client::ControlServiceClient;

/// Client-side TLS: the CA that signed the server's certificate, the name to check it against,
/// and, for mTLS, the client's own certificate and key (all PEM).
#[derive(Debug, Clone)]
pub struct ClientTls {
    pub ca_pem: Vec<u8>,
    pub domain: String,
    pub identity_pem: Option<(Vec<u8>, Vec<u8>)>,
}

impl ClientTls {
    /// Server authentication by the CA in `ca_file` (PEM); the certificate's name is `domain`,
    /// or the host of `url` when not given.
    pub fn from_ca_file(
        ca_file: &std::path::Path,
        domain: Option<String>,
        url: &str,
    ) -> std::io::Result<Self> {
        let ca_pem = std::fs::read(ca_file)?;
        let domain = domain.unwrap_or_else(|| {
            url.split("://")
                .nth(1)
                .and_then(|h| h.split(['/', ':']).next())
                .unwrap_or("localhost")
                .to_string()
        });
        Ok(Self {
            ca_pem,
            domain,
            identity_pem: None,
        })
    }
}

/// Where and how to connect.
#[derive(Debug, Clone)]
pub struct ClientConfig {
    /// `http://host:port`, or `https://host:port` with [`ClientConfig::tls`].
    pub url: String,
    /// Sent as `authorization: Bearer <token>` on every call.
    pub token: Option<String>,
    pub tls: Option<ClientTls>,
}

impl ClientConfig {
    pub fn plaintext(url: impl Into<String>) -> Self {
        Self {
            url: url.into(),
            token: None,
            tls: None,
        }
    }

    pub fn with_token(mut self, token: impl Into<String>) -> Self {
        self.token = Some(token.into());
        self
    }

    pub fn with_tls(mut self, tls: ClientTls) -> Self {
        self.tls = Some(tls);
        self
    }
}

/// Adds the bearer token to every call.
#[derive(Clone)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            request.metadata_mut().insert("authorization", v.clone());
        }
        Ok(request)
    }
}

/// The generated client with the token interceptor, for calls this module does not wrap.
pub type RawClient = ControlServiceClient<InterceptedService<Channel, BearerToken>>;

/// A connection could not be made.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("url '{url}': {source}")]
    Url {
        url: String,
        source: tonic::transport::Error,
    },
    #[error("token: not a valid header value (printable ASCII only)")]
    Token,
    #[error(
        "a bearer token over plain http to '{url}' is readable by anyone on the network: use \
         https (a CA) or a loopback url"
    )]
    PlaintextToken { url: String },
    #[error("'{url}': a Unix socket carries no TLS (its file permissions are the access control)")]
    UnixTls { url: String },
    #[error("TLS: {0}")]
    Tls(tonic::transport::Error),
    #[error("connecting to {url}: {source}")]
    Connect {
        url: String,
        source: tonic::transport::Error,
    },
    #[error(transparent)]
    Status(#[from] Status),
    #[error("the stream ended")]
    StreamEnded,
    /// The server answered nothing (or took nothing) for this long (the edge agent's link).
    #[error("the server was silent for {0:?}")]
    Silent(std::time::Duration),
    /// A framed Control stream ([`frames`]) failed or was ended by the server.
    #[error("framed stream: {0}")]
    Framed(#[from] frames::FramedError),
    #[error("the server sent {0} where an attach answer was due")]
    Unexpected(String),
}

/// Whether an `http://HOST:PORT` url names this host (`localhost` or a loopback address).
pub fn is_loopback_url(url: &str) -> bool {
    let rest = url.split_once("://").map_or(url, |(_, r)| r);
    let authority = rest.split('/').next().unwrap_or("");
    let host = match authority.rsplit_once(':') {
        Some((h, port)) if port.chars().all(|c| c.is_ascii_digit()) => h,
        _ => authority,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host.eq_ignore_ascii_case("localhost")
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// A connected client.
#[derive(Clone)]
pub struct Client {
    inner: RawClient,
}

fn bearer(cfg: &ClientConfig) -> Result<BearerToken, ClientError> {
    if cfg.token.is_some() && cfg.url.starts_with("http://") && !is_loopback_url(&cfg.url) {
        return Err(ClientError::PlaintextToken {
            url: cfg.url.clone(),
        });
    }
    let token = cfg
        .token
        .as_ref()
        .map(|t| {
            format!("Bearer {t}")
                .parse()
                .map_err(|_| ClientError::Token)
        })
        .transpose()?;
    Ok(BearerToken(token))
}

/// The generated `ExperimentService` client with the token interceptor.
pub type ExperimentClient =
    crate::wire::proto::v1::experiment_service_client::ExperimentServiceClient<
        InterceptedService<Channel, BearerToken>,
    >;

/// Connects an `ExperimentService` client.
pub async fn experiments(cfg: &ClientConfig) -> Result<ExperimentClient, ClientError> {
    let channel = channel(cfg).await?;
    Ok(
        crate::wire::proto::v1::experiment_service_client::ExperimentServiceClient::with_interceptor(
            channel,
            bearer(cfg)?,
        )
        .max_decoding_message_size(crate::wire::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(crate::wire::MAX_MESSAGE_BYTES),
    )
}

/// The generated `AgentService` client with the token interceptor (edge agents).
pub type AgentClient = crate::wire::proto::v1::agent_service_client::AgentServiceClient<
    InterceptedService<Channel, BearerToken>,
>;

/// Connects an `AgentService` client.
pub async fn agents(cfg: &ClientConfig) -> Result<AgentClient, ClientError> {
    let channel = channel(cfg).await?;
    Ok(
        crate::wire::proto::v1::agent_service_client::AgentServiceClient::with_interceptor(
            channel,
            bearer(cfg)?,
        )
        .max_decoding_message_size(crate::wire::MAX_MESSAGE_BYTES)
        .max_encoding_message_size(crate::wire::MAX_MESSAGE_BYTES),
    )
}

impl Client {
    pub async fn connect(cfg: &ClientConfig) -> Result<Self, ClientError> {
        let channel = channel(cfg).await?;
        let inner = ControlServiceClient::with_interceptor(channel, bearer(cfg)?)
            .max_decoding_message_size(crate::wire::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(crate::wire::MAX_MESSAGE_BYTES);
        Ok(Self { inner })
    }

    /// The generated client underneath.
    pub fn raw(&mut self) -> &mut RawClient {
        &mut self.inner
    }

    pub async fn create_session(
        &mut self,
        req: pb::CreateSessionRequest,
    ) -> Result<pb::CreateSessionResponse, Status> {
        Ok(self.inner.create_session(req).await?.into_inner())
    }

    pub async fn get_session(&mut self, id: &str) -> Result<pb::Session, Status> {
        let req = pb::GetSessionRequest {
            session_id: id.to_string(),
        };
        Ok(self.inner.get_session(req).await?.into_inner())
    }

    /// The caller's own sessions.
    pub async fn list_sessions(&mut self) -> Result<Vec<pb::Session>, Status> {
        let req = pb::ListSessionsRequest {};
        Ok(self.inner.list_sessions(req).await?.into_inner().sessions)
    }

    pub async fn close_session(&mut self, id: &str) -> Result<(), Status> {
        let req = pb::CloseSessionRequest {
            session_id: id.to_string(),
        };
        self.inner.close_session(req).await?;
        Ok(())
    }

    /// Opens a Control stream on a session: sends the attach and waits for its answer.
    pub async fn open(&mut self, session_id: &str) -> Result<ControlStream, ClientError> {
        let (tx, rx) = mpsc::channel(256);
        let attach = pb::ControlRequest {
            msg: Some(pb::control_request::Msg::Attach(pb::Attach {
                session_id: session_id.to_string(),
            })),
        };
        tx.send(attach)
            .await
            .map_err(|_| ClientError::StreamEnded)?;
        let mut inbound = self
            .inner
            .control(ReceiverStream::new(rx))
            .await?
            .into_inner();
        match inbound.message().await?.and_then(|m| m.msg) {
            Some(pb::control_response::Msg::Attached(a)) => Ok(ControlStream {
                sender: ControlSender { tx },
                inbound,
                session: a.session.unwrap_or_default(),
            }),
            Some(other) => Err(ClientError::Unexpected(format!("{other:?}"))),
            None => Err(ClientError::StreamEnded),
        }
    }
}

/// The server's answer to one state sample.
#[derive(Debug, Clone, PartialEq)]
pub enum Reply {
    Torque(pb::TorqueCommand),
    /// The sample was refused; the session is unchanged.
    Rejected(pb::Event),
}

/// An attached Control stream.
pub struct ControlStream {
    sender: ControlSender,
    inbound: Streaming<pb::ControlResponse>,
    /// The session as it was at the attach.
    pub session: pb::Session,
}

/// The sending half of a Control stream (cheap to clone); dropping every copy ends the client's
/// side.
#[derive(Clone)]
pub struct ControlSender {
    tx: mpsc::Sender<pb::ControlRequest>,
}

impl ControlSender {
    /// Sends any client message.
    pub async fn send(&self, msg: pb::control_request::Msg) -> Result<(), ClientError> {
        self.tx
            .send(pb::ControlRequest { msg: Some(msg) })
            .await
            .map_err(|_| ClientError::StreamEnded)
    }

    /// Sends one state sample (empty `qd_rad_s` when the server estimates velocities).
    pub async fn send_state(
        &self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
    ) -> Result<(), ClientError> {
        self.send_sample(seq, t_s, q_rad, qd_rad_s, false).await
    }

    /// Sends one state sample, marked `restart` or not: a restart starts the session afresh at
    /// this sample (`StateSample.restart`: empty controller memory, and with a from-state
    /// session the reference from this state).
    pub async fn send_sample(
        &self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
        restart: bool,
    ) -> Result<(), ClientError> {
        self.send(pb::control_request::Msg::State(pb::StateSample {
            seq,
            t_s,
            q_rad: q_rad.to_vec(),
            qd_rad_s: qd_rad_s.to_vec(),
            restart,
        }))
        .await
    }
}

impl ControlStream {
    /// Sends any client message.
    pub async fn send(&self, msg: pb::control_request::Msg) -> Result<(), ClientError> {
        self.sender.send(msg).await
    }

    /// The two halves, for a sender and a reader that run apart.
    pub fn split(self) -> (ControlSender, Streaming<pb::ControlResponse>) {
        (self.sender, self.inbound)
    }

    /// Sends one state sample (empty `qd_rad_s` when the server estimates velocities).
    pub async fn send_state(
        &self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
    ) -> Result<(), ClientError> {
        self.sender.send_state(seq, t_s, q_rad, qd_rad_s).await
    }

    /// Replaces or splices the reference trajectory.
    pub async fn update_trajectory(&self, update: pb::TrajectoryUpdate) -> Result<(), ClientError> {
        self.send(pb::control_request::Msg::Trajectory(update))
            .await
    }

    /// The next server message; `None` when the server ended the stream.
    pub async fn next(&mut self) -> Result<Option<pb::control_response::Msg>, Status> {
        Ok(self.inbound.message().await?.and_then(|m| m.msg))
    }

    /// Sends a sample and waits for its answer, skipping events that are not about it (warnings,
    /// trajectory ends, rejected updates).
    pub async fn step(
        &mut self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
    ) -> Result<Reply, ClientError> {
        self.send_state(seq, t_s, q_rad, qd_rad_s).await?;
        loop {
            match self.next().await?.ok_or(ClientError::StreamEnded)? {
                pb::control_response::Msg::Torque(t) => return Ok(Reply::Torque(t)),
                pb::control_response::Msg::Event(e)
                    if e.kind == pb::EventKind::SampleRejected as i32 && e.seq == seq =>
                {
                    return Ok(Reply::Rejected(e))
                }
                _ => continue,
            }
        }
    }

    /// Ends the client's side; the server keeps the session for a re-attach.
    pub fn finish(self) -> Streaming<pb::ControlResponse> {
        self.inbound
    }
}

/// A channel to the server per `cfg` (TLS when configured).
async fn channel(cfg: &ClientConfig) -> Result<tonic::transport::Channel, ClientError> {
    // Before any connection: a token must never leave in clear.
    bearer(cfg)?;
    if let Some(path) = crate::wire::unix_path(&cfg.url) {
        return unix_channel(cfg, path).await;
    }
    let mut endpoint = Endpoint::from_shared(cfg.url.clone())
        .map_err(|source| ClientError::Url {
            url: cfg.url.clone(),
            source,
        })?
        .tcp_nodelay(true)
        .http2_keep_alive_interval(std::time::Duration::from_secs(10));
    if let Some(tls) = &cfg.tls {
        let mut t = ClientTlsConfig::new()
            .ca_certificate(Certificate::from_pem(&tls.ca_pem))
            .domain_name(tls.domain.clone());
        if let Some((cert, key)) = &tls.identity_pem {
            t = t.identity(Identity::from_pem(cert, key));
        }
        endpoint = endpoint.tls_config(t).map_err(ClientError::Tls)?;
    }
    let channel = endpoint
        .connect()
        .await
        .map_err(|source| ClientError::Connect {
            url: cfg.url.clone(),
            source,
        })?;
    Ok(channel)
}

/// A channel over a Unix domain socket (`unix:/run/torqued/torqued.sock`): the server on the
/// same host, the socket file's permissions as the access control; no TLS (nothing crosses a
/// network). The URI the connector is given is a placeholder: the path is what connects.
async fn unix_channel(
    cfg: &ClientConfig,
    path: std::path::PathBuf,
) -> Result<tonic::transport::Channel, ClientError> {
    if cfg.tls.is_some() {
        return Err(ClientError::UnixTls {
            url: cfg.url.clone(),
        });
    }
    let endpoint = Endpoint::from_static("http://localhost")
        .http2_keep_alive_interval(std::time::Duration::from_secs(10));
    let connector = tower::service_fn(move |_: tonic::transport::Uri| {
        let path = path.clone();
        async move {
            let stream = tokio::net::UnixStream::connect(path).await?;
            // Woken for reading only: no wake-up each time the server reads a sample.
            let stream = crate::unix_stream::UnixStream::from_std(stream.into_std()?)?;
            Ok::<_, std::io::Error>(hyper_util::rt::TokioIo::new(stream))
        }
    });
    endpoint
        .connect_with_connector(connector)
        .await
        .map_err(|source| ClientError::Connect {
            url: cfg.url.clone(),
            source,
        })
}

/// The gRPC health status (grpc.health.v1) of `service` on the server (`""`: the server as a
/// whole): `true` when SERVING. For container health checks (`torqued health`).
pub async fn is_serving(cfg: &ClientConfig, service: &str) -> Result<bool, ClientError> {
    use tonic_health::pb::{health_client::HealthClient, HealthCheckRequest};
    let mut health = HealthClient::new(channel(cfg).await?);
    let answer = health
        .check(HealthCheckRequest {
            service: service.to_string(),
        })
        .await?
        .into_inner();
    Ok(answer.status == tonic_health::pb::health_check_response::ServingStatus::Serving as i32)
}

/// A request for a session on the `paper-arm` preset with DFONTSM-STA and a gain preset
/// (`paper-sim` or `paper-experiment`), client velocities, 1 ms, the paper's benchmark sinusoid.
pub fn preset_request(gains: &str) -> pb::CreateSessionRequest {
    pb::CreateSessionRequest {
        model: Some(pb::ArmModelSpec {
            source: Some(pb::arm_model_spec::Source::Preset("paper-arm".into())),
        }),
        controller: Some(pb::ControllerSpec {
            kind: pb::ControllerKind::DfontsmSta as i32,
            gains: Some(pb::controller_spec::Gains::Preset(gains.into())),
        }),
        control_period_s: 1e-3,
        velocity_source: pb::VelocitySource::Client as i32,
        initial_trajectory: Some(pb::Trajectory {
            kind: Some(pb::trajectory::Kind::Sinusoid(pb::Sinusoid {
                joints: [0.5, 0.4, 0.6, 0.8]
                    .iter()
                    .map(|&a| pb::SineJoint {
                        amplitude_rad: a,
                        frequency_hz: 0.25,
                        phase_rad: 0.0,
                        offset_rad: 0.0,
                    })
                    .collect(),
            })),
        }),
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Before, a token went in clear to any http:// server.
    #[tokio::test]
    async fn a_token_is_never_sent_in_clear_beyond_this_host() {
        let remote = ClientConfig::plaintext("http://controller.lab:50051").with_token("t");
        match Client::connect(&remote).await {
            Err(ClientError::PlaintextToken { url }) => assert!(url.contains("controller.lab")),
            Err(e) => panic!("{e}"),
            Ok(_) => panic!("connected"),
        }
        assert!(bearer(&ClientConfig::plaintext("http://127.0.0.1:1").with_token("t")).is_ok());
        assert!(
            bearer(&ClientConfig::plaintext("http://controller.lab:1")).is_ok(),
            "no token"
        );
        assert!(is_loopback_url("http://localhost:50051"));
        assert!(is_loopback_url("http://[::1]:50051"));
        assert!(!is_loopback_url("http://localhost.evil.example:1"));
    }
}
