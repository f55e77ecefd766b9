//! `torqued.v1.ControlService`: controller sessions over gRPC.
//!
//! CreateSession / GetSession / ListSessions / CloseSession, the bidirectional Control stream
//! (attach, trajectory updates, one TorqueCommand or one rejection event per state sample, in
//! order), ControlBatch (the same for several sessions on one stream, a message per tick:
//! [`batch_stream`]), Echo and EchoStream (the transport's floor), limits on sessions in all and per
//! principal, message size limits, bearer tokens ([`auth`]), optional TLS / mTLS, Prometheus
//! metrics ([`metrics`]), gRPC health and reflection (v1 and v1alpha), expiry of sessions left
//! without a stream, and a shutdown that turns health NOT_SERVING, ends attached streams and waits
//! a bounded time.
//!
//! The per-sample work of a stream is: decode (tonic), validate + controller step
//! ([`crate::session::Session::step`], no allocation), a few relaxed atomic adds for the metrics,
//! encode (the reply's repeated fields are allocated by prost).

pub mod agents;
pub mod arms;
pub mod auth;
mod batch_stream;
pub mod config;
pub mod connection_threads;
pub mod errors;
pub mod experiments;
pub mod frames;
pub mod listener;
pub mod quota;
pub mod registry;
mod stream;

pub use batch_stream::MAX_BATCH_SESSIONS;

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::session::Session;
use crate::telemetry::{self as metrics, Metrics};
use crate::wire::convert;
use crate::wire::proto::server_v1::control_service_server::{ControlService, ControlServiceServer};
use crate::wire::proto::v1 as pb;
use crate::wire::stream_messages::{
    BatchRequestIn, BatchResponseOut, ControlRequestIn, ControlResponseOut,
};
use crate::wire::MAX_MESSAGE_BYTES;
use auth::{principal_of, Authenticator, Tokens};
use registry::{Registry, SessionInfo};

/// How many sessions a server hosts and how long an unattached one is kept.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    pub max_sessions: usize,
    /// The most sessions one principal may have at once.
    pub max_sessions_per_principal: usize,
    /// A session with no stream (new, or whose stream ended) is freed after this long.
    pub detach_grace: Duration,
    /// How long a Control stream may take to send its Attach before it is ended
    /// (DEADLINE_EXCEEDED): a stream that never attaches holds an HTTP/2 stream and a task.
    pub attach_timeout: Duration,
    /// Concurrent HTTP/2 streams one connection may have open (SETTINGS_MAX_CONCURRENT_STREAMS):
    /// further ones wait for a free slot, so one connection cannot hold every handler.
    pub max_streams_per_connection: u32,
}

/// Concurrent streams per connection, unless configured: an edge agent needs two (its Control
/// stream and its AgentService stream) plus a call or two at a time.
pub const DEFAULT_MAX_STREAMS_PER_CONNECTION: u32 = 32;

/// The sessions one principal may hold by default: a quarter of the server's, at least one,
/// so one client cannot take every session and lock the edge agent out.
pub fn default_sessions_per_principal(max_sessions: usize) -> usize {
    (max_sessions / 4).max(1)
}

/// How long a Control stream may wait before its Attach, unless configured.
pub const DEFAULT_ATTACH_TIMEOUT: Duration = Duration::from_secs(5);

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_sessions: 64,
            max_sessions_per_principal: default_sessions_per_principal(64),
            detach_grace: Duration::from_secs(10),
            attach_timeout: DEFAULT_ATTACH_TIMEOUT,
            max_streams_per_connection: DEFAULT_MAX_STREAMS_PER_CONNECTION,
        }
    }
}

/// How a server runs, beyond its listener.
pub struct ServeOptions {
    pub limits: Limits,
    /// `None`: no authentication (every caller is [`auth::Principal::anonymous`]).
    pub tokens: Option<Tokens>,
    pub tls: Option<tonic::transport::ServerTlsConfig>,
    /// How long a shutdown waits for calls and streams to finish before it gives up on them.
    pub shutdown_grace: Duration,
    /// Where to serve `GET /metrics` (plain HTTP), if anywhere.
    pub metrics_listener: Option<tokio::net::TcpListener>,
    /// Shared with the caller, who may read them (tests do).
    pub metrics: Arc<Metrics>,
    /// The experiment queue; `None`: ExperimentService answers FAILED_PRECONDITION.
    pub experiments: Option<experiments::ExperimentOptions>,
    /// A store the caller opened, used instead of the one `experiments.storage` names (which
    /// must still be set: it says how experiments run). For a program that embeds the server
    /// with a store of its own, and for tests that make a store fail.
    pub experiment_store: Option<Arc<dyn crate::experiment::store::Store>>,
    /// Threads serving connections, each on a current-thread runtime of its own
    /// ([`connection_threads`]); at least one.
    pub connection_threads: usize,
}

impl Default for ServeOptions {
    fn default() -> Self {
        Self {
            limits: Limits::default(),
            tokens: None,
            tls: None,
            shutdown_grace: Duration::from_secs(5),
            metrics_listener: None,
            metrics: Arc::new(Metrics::default()),
            experiments: None,
            experiment_store: None,
            connection_threads: crate::runtime_threads::default_count(),
        }
    }
}

/// The service state shared by all calls.
pub struct Service {
    registry: Arc<Registry>,
    metrics: Arc<Metrics>,
    /// Turns true when the server is stopping: every attached stream ends.
    stopping: tokio::sync::watch::Receiver<bool>,
}

impl Service {
    /// A service, and the switch that tells its streams the server is stopping.
    pub fn new(limits: Limits, metrics: Arc<Metrics>) -> (Self, tokio::sync::watch::Sender<bool>) {
        let (stop, stopping) = tokio::sync::watch::channel(false);
        (
            Self {
                registry: Arc::new(Registry::new(limits)),
                metrics,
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

type ControlStream = Pin<Box<dyn Stream<Item = Result<ControlResponseOut, Status>> + Send>>;
type BatchStream = Pin<Box<dyn Stream<Item = Result<BatchResponseOut, Status>> + Send>>;

#[tonic::async_trait]
impl ControlService for Service {
    async fn create_session(
        &self,
        request: Request<pb::CreateSessionRequest>,
    ) -> Result<Response<pb::CreateSessionResponse>, Status> {
        let result = (|| {
            let caller = principal_of(&request)?;
            let req = request.get_ref();
            let cfg = convert::session_config(req)?;
            let model_name = cfg.model.name().to_string();
            let (session, warnings) = Session::new(cfg).map_err(|e| match e {
                crate::session::SessionError::Rejected(r) => {
                    convert::invalid(&r.field, r.reason).into()
                }
                other => Status::invalid_argument(other.to_string()),
            })?;
            let info = self.registry.insert(session, &model_name, &caller)?;
            tracing::info!(
                session = %info.id, owner = %caller, model = %info.model_name,
                controller = ?info.kind, dof = info.dof, "session created"
            );
            Ok(Response::new(pb::CreateSessionResponse {
                session: Some(session_message(&info)),
                warnings,
            }))
        })();
        result
    }

    async fn get_session(
        &self,
        request: Request<pb::GetSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let result = principal_of(&request)
            .and_then(|caller| self.registry.get(&request.get_ref().session_id, &caller))
            .map(|info| Response::new(session_message(&info)));
        result
    }

    async fn list_sessions(
        &self,
        request: Request<pb::ListSessionsRequest>,
    ) -> Result<Response<pb::ListSessionsResponse>, Status> {
        let result = principal_of(&request).map(|caller| {
            let sessions = self
                .registry
                .list(&caller)
                .iter()
                .map(session_message)
                .collect();
            Response::new(pb::ListSessionsResponse { sessions })
        });
        result
    }

    async fn close_session(
        &self,
        request: Request<pb::CloseSessionRequest>,
    ) -> Result<Response<pb::CloseSessionResponse>, Status> {
        let id = &request.get_ref().session_id;
        let result = principal_of(&request).and_then(|caller| {
            self.registry.close(id, &caller)?;
            tracing::info!(session = %id, owner = %caller, "session closed");
            Ok(Response::new(pb::CloseSessionResponse {}))
        });
        result
    }

    type ControlStream = ControlStream;

    async fn control(
        &self,
        request: Request<Streaming<ControlRequestIn>>,
    ) -> Result<Response<Self::ControlStream>, Status> {
        let result = self.attach(request).await;
        result
    }

    type ControlBatchStream = BatchStream;

    async fn control_batch(
        &self,
        request: Request<Streaming<BatchRequestIn>>,
    ) -> Result<Response<Self::ControlBatchStream>, Status> {
        let result = self.attach_batch(request).await;
        result
    }

    type EchoStreamStream = Pin<Box<dyn Stream<Item = Result<pb::EchoResponse, Status>> + Send>>;

    async fn echo_stream(
        &self,
        request: Request<Streaming<pb::EchoRequest>>,
    ) -> Result<Response<Self::EchoStreamStream>, Status> {
        // Built like the Control stream (the transport polls the loop), minus the controller.
        let state = (request.into_inner(), self.stopping.clone());
        let replies =
            futures_util::stream::unfold(state, |(mut inbound, mut stopping)| async move {
                let stream::Read::Message(m) = stream::read(&mut inbound, &mut stopping).await
                else {
                    return None;
                };
                Some((
                    Ok(pb::EchoResponse { payload: m.payload }),
                    (inbound, stopping),
                ))
            });
        Ok(Response::new(Box::pin(replies) as Self::EchoStreamStream))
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

impl Service {
    /// Reads the attach, takes the session's core, and returns the reply stream that serves it.
    async fn attach(
        &self,
        request: Request<Streaming<ControlRequestIn>>,
    ) -> Result<Response<ControlStream>, Status> {
        let caller = principal_of(&request)?;
        let mut inbound = request.into_inner();
        let first = self.first_message(&mut inbound, "Control").await?;
        let Some(pb::control_request::Msg::Attach(attach)) = &first.0.msg else {
            return Err(Status::invalid_argument(
                "attach: the first message of a Control stream must be an attach",
            ));
        };
        let held = self.hold(&attach.session_id, &caller)?;
        tracing::info!(session = %held.info.id, owner = %caller, "stream attached");
        let attached =
            stream::Attached::new(held, self.metrics.clone(), self.stopping.clone(), inbound);
        Ok(Response::new(
            Box::pin(attached.into_stream()) as ControlStream
        ))
    }

    /// Reads the batch attach, takes every session's core (all or none), and returns the reply
    /// stream that serves them.
    async fn attach_batch(
        &self,
        request: Request<Streaming<BatchRequestIn>>,
    ) -> Result<Response<BatchStream>, Status> {
        let caller = principal_of(&request)?;
        let mut inbound = request.into_inner();
        let first = self.first_message(&mut inbound, "ControlBatch").await?;
        let Some(pb::batch_request::Msg::Attach(attach)) = &first.0.msg else {
            return Err(Status::invalid_argument(
                "attach: the first message of a ControlBatch stream must be an attach",
            ));
        };
        let batch = batch_stream::HeldBatch::hold_all(
            &attach.session_ids,
            "attach.session_ids",
            self.metrics.clone(),
            |id| self.hold(id, &caller),
        )
        .map_err(|refusal| {
            let mut status = refusal.status;
            if let Ok(v) = refusal.field.parse() {
                status.metadata_mut().insert(convert::FIELD_TRAILER, v);
            }
            status
        })?;
        tracing::info!(sessions = batch.len(), owner = %caller, "batch stream attached");
        let attached = batch_stream::BatchAttached::new(
            batch,
            self.metrics.clone(),
            self.stopping.clone(),
            inbound,
        );
        Ok(Response::new(
            Box::pin(attached.into_stream()) as BatchStream
        ))
    }

    /// A stream's first message, within the attach timeout.
    async fn first_message<T: prost::Message + Default>(
        &self,
        inbound: &mut Streaming<T>,
        rpc: &str,
    ) -> Result<T, Status> {
        let limit = self.registry.limits().attach_timeout;
        tokio::time::timeout(limit, inbound.message())
            .await
            .map_err(|_| {
                Status::deadline_exceeded(format!(
                    "attach: none within {} s of opening the {rpc} stream",
                    limit.as_secs_f64()
                ))
            })??
            .ok_or_else(|| Status::invalid_argument("attach: the stream ended before an attach"))
    }

    /// Takes one session's core from the registry for a stream.
    fn hold(&self, id: &str, caller: &auth::Principal) -> Result<stream::Held, Status> {
        let (core, info, closed) = self.registry.attach(id, caller)?;
        Ok(stream::Held::new(
            core,
            info,
            closed,
            self.registry.clone(),
            self.metrics.clone(),
        ))
    }
}

/// The experiment service's name for gRPC health checks.
pub const EXPERIMENT_SERVICE: &str = "torqued.v1.ExperimentService";

/// Serves on an already bound listener until `shutdown` resolves; then health turns
/// NOT_SERVING, attached streams are ended (UNAVAILABLE), and the server stops once its calls are
/// done or `shutdown_grace` has passed. It returns once the experiment store is closed (so the
/// same data directory can be opened again at once), or after another `shutdown_grace` if
/// something still holds it. The listener is TCP or a Unix socket ([`listener`]); TCP_NODELAY is
/// set on every accepted TCP connection (tonic does not when given a listener). Connections are
/// served on `options.connection_threads` threads of their own ([`connection_threads`]); the
/// server's own tasks run on the caller's runtime.
pub async fn serve_on(
    listener: impl Into<listener::Listener>,
    options: ServeOptions,
    shutdown: impl std::future::Future<Output = ()> + Send,
) -> Result<(), ServeError> {
    let incoming = listener.into().incoming();
    let ServeOptions {
        limits,
        tokens,
        tls,
        shutdown_grace,
        metrics_listener,
        metrics,
        experiments,
        experiment_store,
        connection_threads,
    } = options;
    if tokens.as_ref().is_some_and(|t| t.is_empty()) {
        return Err(ServeError::NoTokens);
    }
    let (queue, admins, workers, arm_run_margin, arms, experiment_limits) = match experiments {
        None => (
            None,
            Vec::new(),
            0,
            crate::experiment::arm_worker::DEFAULT_RUN_MARGIN,
            arms::ArmAccess::open(),
            experiments::ExperimentLimits::default(),
        ),
        Some(o) => {
            let store = match experiment_store {
                Some(store) => {
                    tracing::info!(workers = o.workers, "experiment store: the caller's");
                    store
                }
                None => {
                    let opts = o.clone();
                    let (store, what) =
                        tokio::task::spawn_blocking(move || experiments::open_store(&opts))
                            .await
                            .map_err(|e| ServeError::Store(e.to_string()))?
                            .map_err(|e| ServeError::Store(e.to_string()))?;
                    tracing::info!(workers = o.workers, "experiment store open: {what}");
                    store
                }
            };
            (
                Some(crate::experiment::scheduler::Queue::new(store)),
                o.admins,
                o.workers,
                o.arm_run_margin,
                o.arms,
                o.limits,
            )
        }
    };
    // Kept to the end: once every call and run in flight has let go of the store, this last
    // reference closes it (with SQLite: the connection, then the data directory's lock).
    let last_store = queue.as_ref().map(|q| q.store.clone());
    let (workers_stop, workers_stopping) = tokio::sync::watch::channel(false);
    let worker_tasks = queue.as_ref().map_or_else(Vec::new, |q| {
        crate::experiment::scheduler::spawn(q.clone(), workers, workers_stopping)
    });
    let arms = Arc::new(arms);
    let experiment_service =
        experiments::Experiments::new(queue.clone(), admins, arms.clone(), experiment_limits);
    let agent_service = agents::Agents::new(
        queue.clone(),
        workers_stop.subscribe(),
        arm_run_margin,
        arms,
    );
    let (service, stop) = Service::new(limits, metrics.clone());
    // Frees sessions left without a stream past the grace period.
    let registry = service.registry.clone();
    let sweep = (limits.detach_grace / 4).max(Duration::from_millis(50));
    let reaper = tokio::spawn(async move {
        let mut tick = tokio::time::interval(sweep);
        loop {
            tick.tick().await;
            registry.expire(Instant::now());
        }
    });
    let scraper = metrics_listener.map(|l| {
        let registry = service.registry.clone();
        let metrics = metrics.clone();
        tokio::spawn(metrics::serve_http(l, move || {
            metrics.render(registry.len())
        }))
    });
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_serving::<ControlServiceServer<Service>>().await;
    // NOT_SERVING when experiments are off: a probe of this service learns whether it can submit.
    let experiments_status = if queue.is_some() {
        tonic_health::ServingStatus::Serving
    } else {
        tonic_health::ServingStatus::NotServing
    };
    health
        .set_service_status(EXPERIMENT_SERVICE, experiments_status)
        .await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(crate::wire::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1()?;
    let reflection_v1alpha = reflection().build_v1alpha()?;
    let mut stopped = stop.subscribe();
    let stopping = async move {
        shutdown.await;
        tracing::info!("shutting down: health NOT_SERVING, ending streams");
        health
            .set_not_serving::<ControlServiceServer<Service>>()
            .await;
        health
            .set_service_status(EXPERIMENT_SERVICE, tonic_health::ServingStatus::NotServing)
            .await;
        health
            .set_service_status("", tonic_health::ServingStatus::NotServing)
            .await;
        // Streams would otherwise keep the graceful shutdown waiting for ever.
        let _ = stop.send(true);
        // Runs in flight stop where they are: SQLite re-queues them when it next opens,
        // PostgreSQL when their lease runs out.
        if let Some(q) = &queue {
            q.stopping.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        let _ = workers_stop.send(true);
    };
    let tokens = tokens.map(Arc::new);
    // The framed Control streams on the Unix sockets: the same sessions, tokens and stop switch.
    let frames = Arc::new(frames::Frames::new(
        service.registry.clone(),
        metrics.clone(),
        tokens.clone(),
        service.stopping.clone(),
    ));
    let authenticator = Authenticator::new(tokens);
    let authenticated = tonic::service::interceptor::InterceptedService::new(
        service.into_server(),
        authenticator.clone(),
    );
    let experiments_authenticated = tonic::service::interceptor::InterceptedService::new(
        experiment_service.into_server(),
        authenticator.clone(),
    );
    let agents_authenticated = tonic::service::interceptor::InterceptedService::new(
        agent_service.into_server(),
        authenticator,
    );
    let mut builder = tonic::transport::Server::builder()
        .max_concurrent_streams(Some(limits.max_streams_per_connection))
        .http2_keepalive_interval(Some(Duration::from_secs(10)))
        .http2_keepalive_timeout(Some(Duration::from_secs(20)));
    if let Some(tls) = tls {
        builder = builder.tls_config(tls)?;
    }
    let router = builder
        .layer(errors::CountErrorsLayer::new(metrics.clone()))
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(authenticated)
        .add_service(experiments_authenticated)
        .add_service(agents_authenticated);
    // Each connection thread serves its own copy of the services on the connections it is dealt.
    let threads = crate::runtime_threads::RuntimeThreads::spawn(connection_threads, "torqued-conn")
        .map_err(ServeError::Threads)?;
    let (dispatcher, incomings) = connection_threads::dispatcher(connection_threads);
    let servers: Vec<_> = threads
        .handles()
        .zip(incomings)
        // The dispatcher ending a thread's incoming connections starts its graceful stop.
        .map(|(h, incoming)| {
            h.spawn(
                router
                    .clone()
                    .serve_with_incoming_shutdown(incoming, std::future::pending()),
            )
        })
        .collect();
    drop(router);
    let served = async {
        let sniff_within = limits.attach_timeout;
        dispatcher
            .run(incoming, stopping, frames.clone(), sniff_within)
            .await;
        for s in servers {
            s.await.map_err(|e| ServeError::Thread(e.to_string()))??;
        }
        // A framed stream sees the stop within frames::STOP_POLL.
        while frames.active() > 0 {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        Ok(())
    };
    let gave_up = async {
        let _ = stopped.wait_for(|s| *s).await;
        tokio::time::sleep(shutdown_grace).await;
    };
    let result = tokio::select! {
        r = served => r,
        _ = gave_up => {
            tracing::warn!(?shutdown_grace, "shutdown: calls still open after the grace period; stopping anyway");
            Ok(())
        }
    };
    // Whatever the grace period left on the connection threads is dropped with their runtimes.
    threads.stop().await;
    reaper.abort();
    for w in worker_tasks {
        w.abort();
    }
    if let Some(s) = scraper {
        s.abort();
    }
    if let Some(store) = last_store {
        // A run in flight stops at its next progress point (≤ 0.25 s of simulation work).
        let deadline = Instant::now() + shutdown_grace;
        while Arc::strong_count(&store) > 1 && Instant::now() < deadline {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        if Arc::strong_count(&store) > 1 {
            tracing::warn!(?shutdown_grace, "shutdown: the experiment store is still in use; it closes when its last user stops");
        }
        // Closing may checkpoint the WAL: off the async threads.
        let _ = tokio::task::spawn_blocking(move || drop(store)).await;
    }
    result
}

/// The server could not be set up or failed.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("authentication is on but no token is configured: nobody could call")]
    NoTokens,
    #[error("reflection: {0}")]
    Reflection(#[from] tonic_reflection::server::Error),
    #[error("transport: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("starting the connection threads: {0}")]
    Threads(std::io::Error),
    #[error("a connection thread's server failed: {0}")]
    Thread(String),
    #[error("{0}")]
    Store(String),
}

/// Binds `addr` (use port 0 for an ephemeral one) and returns the listener and its address.
pub async fn bind(addr: SocketAddr) -> std::io::Result<(tokio::net::TcpListener, SocketAddr)> {
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    Ok((listener, local))
}
