//! `torqued.v1.ControlService`: controller sessions over gRPC (issue 4, first part).
//!
//! Built: CreateSession / GetSession / ListSessions / CloseSession, the bidirectional Control
//! stream (attach, trajectory updates, one TorqueCommand or one rejection event per state sample,
//! in order), Echo, a limit on the number of sessions, message size limits, gRPC health and
//! reflection (v1 and v1alpha), and a shutdown that first ends attached streams (health goes
//! NOT_SERVING), expiry of sessions left without a stream. **Not built yet**: authentication and
//! TLS, per-caller limits, metrics and the load tool (see the README).
//!
//! The per-sample work of a stream is: decode (tonic), validate + controller step
//! ([`crate::session::Session::step`], no allocation), encode (the reply's repeated fields are
//! allocated by prost).

pub mod convert;
pub mod registry;

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio_stream::wrappers::{ReceiverStream, TcpListenerStream};
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::proto::v1 as pb;
use crate::proto::v1::control_service_server::{ControlService, ControlServiceServer};
use crate::session::{Command, Session, StateSample};
use registry::{Registry, SessionInfo};

/// Largest message a client may send (a TOML model or a long waypoint list fits easily).
pub const MAX_MESSAGE_BYTES: usize = 1 << 20;
/// Replies buffered per stream before the server waits for the client to read.
const STREAM_BUFFER: usize = 256;

/// How many sessions a server hosts and how long an unattached one is kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_sessions: usize,
    /// A session with no stream (new, or whose stream ended) is freed after this long.
    pub detach_grace: std::time::Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            detach_grace: std::time::Duration::from_secs(10),
        }
    }
}

/// The service state shared by all calls.
pub struct Service {
    registry: Arc<Registry>,
    /// Turns true when the server is stopping: every attached stream ends.
    stopping: tokio::sync::watch::Receiver<bool>,
}

impl Service {
    /// A service, and the switch that tells its streams the server is stopping.
    pub fn new(limits: Limits) -> (Self, tokio::sync::watch::Sender<bool>) {
        let (stop, stopping) = tokio::sync::watch::channel(false);
        (
            Self {
                registry: Arc::new(Registry::new(limits.max_sessions, limits.detach_grace)),
                stopping,
            },
            stop,
        )
    }

    /// The tonic service with this project's message size limits.
    pub fn into_server(self) -> ControlServiceServer<Self> {
        ControlServiceServer::new(self)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }
}

fn session_message(info: &SessionInfo) -> pb::Session {
    pb::Session {
        id: info.id.clone(),
        model_name: info.model_name.clone(),
        dof: info.dof as u32,
        controller_kind: convert::kind_to_proto(info.kind) as i32,
        control_period_s: info.period_s,
        state: if info.attached {
            pb::SessionState::Attached
        } else {
            pb::SessionState::Idle
        } as i32,
        samples: info.samples,
        last_t_s: info.last_t_s,
    }
}

fn event(kind: pb::EventKind, message: String, field: String, seq: u64) -> pb::ControlResponse {
    pb::ControlResponse {
        msg: Some(pb::control_response::Msg::Event(pb::Event {
            kind: kind as i32,
            message,
            field,
            seq,
        })),
    }
}

type ControlStream = Pin<Box<dyn Stream<Item = Result<pb::ControlResponse, Status>> + Send>>;

#[tonic::async_trait]
impl ControlService for Service {
    async fn create_session(
        &self,
        request: Request<pb::CreateSessionRequest>,
    ) -> Result<Response<pb::CreateSessionResponse>, Status> {
        let req = request.into_inner();
        let cfg = convert::session_config(&req)?;
        let model_name = cfg.model.name().to_string();
        let (session, warnings) = Session::new(cfg).map_err(|e| match e {
            crate::session::SessionError::Rejected(r) => convert::invalid(&r.field, r.reason),
            other => Status::invalid_argument(other.to_string()),
        })?;
        let info = self.registry.insert(session, &model_name)?;
        Ok(Response::new(pb::CreateSessionResponse {
            session: Some(session_message(&info)),
            warnings,
        }))
    }

    async fn get_session(
        &self,
        request: Request<pb::GetSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let info = self.registry.get(&request.into_inner().session_id)?;
        Ok(Response::new(session_message(&info)))
    }

    async fn list_sessions(
        &self,
        _request: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        let sessions = self.registry.list().iter().map(session_message).collect();
        Ok(Response::new(pb::ListSessionsResponse { sessions }))
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        self.registry.close(&request.into_inner().session_id)?;
        Ok(Response::new(pb::CloseSessionResponse {}))
    }

    type ControlStream = ControlStream;

    async fn control(
        &self,
        request: Request<Streaming<pb::ControlRequest>>,
    ) -> Result<Response<Self::ControlStream>, Status> {
        let mut inbound = request.into_inner();
        let first = inbound
            .message()
            .await?
            .ok_or_else(|| Status::invalid_argument("attach: the stream ended before an attach"))?;
        let Some(pb::control_request::Msg::Attach(attach)) = first.msg else {
            return Err(Status::invalid_argument(
                "attach: the first message of a Control stream must be an attach",
            ));
        };
        let id = attach.session_id;
        let (core, info, closed) = self.registry.attach(&id)?;
        let (tx, rx) = mpsc::channel(STREAM_BUFFER);
        let registry = self.registry.clone();
        let mut stopping = self.stopping.clone();
        tokio::spawn(async move {
            let core = run_stream(core, info, &mut inbound, &tx, &closed, &mut stopping).await;
            registry.detach(&id, core);
        });
        Ok(Response::new(
            Box::pin(ReceiverStream::new(rx)) as ControlStream
        ))
    }

    async fn echo(
        &self,
        request: Request<pb::EchoRequest>,
    ) -> Result<Response<pb::EchoResponse>, Status> {
        Ok(Response::new(pb::EchoResponse {
            payload: request.into_inner().payload,
        }))
    }
}

/// Serves one attached stream until the client ends it, the session is closed, or the reply
/// channel is gone; returns the session's core.
async fn run_stream(
    mut core: Box<Session>,
    info: SessionInfo,
    inbound: &mut Streaming<pb::ControlRequest>,
    tx: &mpsc::Sender<Result<pb::ControlResponse, Status>>,
    closed: &std::sync::atomic::AtomicBool,
    stopping: &mut tokio::sync::watch::Receiver<bool>,
) -> Box<Session> {
    let n = core.dof();
    // `Registry::attach` has already marked the info attached.
    let hello = pb::ControlResponse {
        msg: Some(pb::control_response::Msg::Attached(pb::Attached {
            session: Some(session_message(&info)),
        })),
    };
    if tx.send(Ok(hello)).await.is_err() {
        return core;
    }
    let mut cmd = Command::default();
    loop {
        let next = tokio::select! {
            m = inbound.message() => Some(m),
            _ = stopping.wait_for(|stop| *stop) => None,
        };
        let Some(next) = next else {
            let _ = tx
                .send(Err(Status::unavailable("the server is shutting down")))
                .await;
            return core;
        };
        let msg = match next {
            Ok(Some(m)) => m,
            // The client finished or the connection broke: keep the session for a re-attach.
            Ok(None) | Err(_) => return core,
        };
        if closed.load(Ordering::Acquire) {
            let _ = tx
                .send(Err(Status::not_found("the session was closed")))
                .await;
            return core;
        }
        let reply = match msg.msg {
            Some(pb::control_request::Msg::State(s)) => {
                let sample = StateSample {
                    seq: s.seq,
                    t_s: s.t_s,
                    q_rad: &s.q_rad,
                    qd_rad_s: &s.qd_rad_s,
                };
                match core.step(&sample, &mut cmd) {
                    Ok(()) => {
                        let torque = pb::ControlResponse {
                            msg: Some(pb::control_response::Msg::Torque(convert::torque(&cmd, n))),
                        };
                        if cmd.trajectory_ended {
                            if tx.send(Ok(torque)).await.is_err() {
                                return core;
                            }
                            event(
                                pb::EventKind::TrajectoryEnd,
                                "the trajectory ended; holding its last point".into(),
                                String::new(),
                                s.seq,
                            )
                        } else {
                            torque
                        }
                    }
                    Err(r) => event(pb::EventKind::SampleRejected, r.reason, r.field, s.seq),
                }
            }
            Some(pb::control_request::Msg::Trajectory(u)) => {
                let result = convert::trajectory(u.trajectory.as_ref(), "trajectory")
                    .and_then(|t| convert::update_mode(&u).map(|m| (t, m)))
                    .map_err(|s| (String::new(), s.message().to_string()))
                    .and_then(|(t, m)| {
                        core.update_trajectory(t, m)
                            .map_err(|r| (r.field, r.reason))
                    });
                match result {
                    Ok(()) => continue,
                    Err((field, reason)) => event(pb::EventKind::UpdateRejected, reason, field, 0),
                }
            }
            Some(pb::control_request::Msg::Attach(_)) => event(
                pb::EventKind::UpdateRejected,
                "already attached; a stream attaches once".into(),
                "attach".into(),
                0,
            ),
            None => event(
                pb::EventKind::UpdateRejected,
                "empty message".into(),
                "msg".into(),
                0,
            ),
        };
        if tx.send(Ok(reply)).await.is_err() {
            return core;
        }
    }
}

/// Serves on an already bound listener until `shutdown` resolves; then health turns
/// NOT_SERVING, attached streams are ended (UNAVAILABLE) and the server stops. TCP_NODELAY is set
/// on every accepted connection (tonic does not when given a listener).
pub async fn serve_on(
    listener: tokio::net::TcpListener,
    limits: Limits,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), ServeError> {
    let incoming = TcpListenerStream::new(listener).map(|s| {
        if let Ok(stream) = &s {
            // Without it, small replies can wait ~40 ms for Nagle's algorithm.
            let _ = stream.set_nodelay(true);
        }
        s
    });
    let (service, stop) = Service::new(limits);
    // Frees sessions left without a stream past the grace period.
    let registry = service.registry.clone();
    let sweep = (limits.detach_grace / 4).max(std::time::Duration::from_millis(50));
    let reaper = tokio::spawn(async move {
        let mut tick = tokio::time::interval(sweep);
        loop {
            tick.tick().await;
            registry.expire(std::time::Instant::now());
        }
    });
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<ControlServiceServer<Service>>().await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let stopping = async move {
        shutdown.await;
        health
            .set_not_serving::<ControlServiceServer<Service>>()
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        // Streams would otherwise keep the graceful shutdown waiting for ever.
        let _ = stop.send(true);
    };
    let served = tonic::transport::Server::builder()
        .http2_keepalive_interval(Some(std::time::Duration::from_secs(10)))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(service.into_server())
        .serve_with_incoming_shutdown(incoming, stopping)
        .await;
    reaper.abort();
    served?;
    Ok(())
}

/// The server could not be set up or failed.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
}

/// Binds `addr` (use port 0 for an ephemeral one) and returns the listener and its address.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(tokio::net::TcpListener, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}
