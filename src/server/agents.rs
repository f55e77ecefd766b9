//! `torqued.v1.AgentService`: edge agents connect and register their arm. The handler checks the
//! agent's Hello, keeps one agent per arm on this server, and hands the stream to the arm's task
//! ([`crate::experiment::arm_worker`]), which runs the arm's experiments through it.

use std::collections::HashSet;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::mpsc;
use tonic::{Request, Response, Status, Streaming};

use crate::experiment::arm_worker::{serve_arm, AgentLink, Arm, HEARTBEAT_TIMEOUT};
use crate::experiment::scheduler::Queue;
use crate::model::MAX_JOINTS;
use crate::wire::proto::v1 as pb;
use crate::wire::proto::v1::agent_service_server::{AgentService, AgentServiceServer};
use crate::wire::run_timing::{MAX_RUN_MARGIN_S, MAX_SETTLE_S};
use crate::wire::MAX_MESSAGE_BYTES;

use super::arms::ArmAccess;
use super::auth::principal_of;

/// The shortest control period an agent may announce: 10 kHz, above any CANopen cycle (an
/// EPOS4's interpolation period is at least 1 ms).
pub const MIN_CONTROL_PERIOD_S: f64 = 1e-4;
/// The longest: 10 Hz.
pub const MAX_CONTROL_PERIOD_S: f64 = 0.1;

/// The service; `queue` is `None` when the server has no experiment store.
#[derive(Clone)]
pub struct Agents {
    queue: Option<Arc<Queue>>,
    /// Arms with an agent connected to this server.
    connected: Arc<Mutex<HashSet<String>>>,
    shutdown: tokio::sync::watch::Receiver<bool>,
    /// The server's margin on a run's timeout ([`crate::wire::run_timing`]).
    run_margin: Duration,
    /// Which principal may register which arm.
    arms: Arc<ArmAccess>,
    /// The server's main runtime: an arm's task runs there, not on the connection thread that
    /// took the agent's call ([`super::connection_threads`]), so it stops with the server.
    runtime: tokio::runtime::Handle,
}

impl Agents {
    /// Made on the server's main runtime (it keeps a handle to it).
    pub fn new(
        queue: Option<Arc<Queue>>,
        shutdown: tokio::sync::watch::Receiver<bool>,
        run_margin: Duration,
        arms: Arc<ArmAccess>,
    ) -> Self {
        Self {
            queue,
            connected: Arc::default(),
            shutdown,
            run_margin,
            arms,
            runtime: tokio::runtime::Handle::current(),
        }
    }

    pub fn into_server(self) -> AgentServiceServer<Self> {
        AgentServiceServer::new(self)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }
}

fn hello(msg: Option<pb::agent_message::Msg>) -> Result<Arm, Status> {
    let bad = |field: &str, reason: String| Status::invalid_argument(format!("{field}: {reason}"));
    let Some(pb::agent_message::Msg::Hello(h)) = msg else {
        return Err(bad("hello", "the first message must be a Hello".into()));
    };
    crate::wire::arm_name::check_arm_name(&h.arm).map_err(|r| bad("hello.arm", r))?;
    let dof = h.dof as usize;
    if !(1..=MAX_JOINTS).contains(&dof) {
        return Err(bad("hello.dof", format!("1 to {MAX_JOINTS}, got {dof}")));
    }
    // NaN is outside the range too. The lower bound keeps a run's samples countable: the
    // server sizes a run's buffers from `duration / period` (capped, see `ArmRun`).
    if !(MIN_CONTROL_PERIOD_S..=MAX_CONTROL_PERIOD_S).contains(&h.control_period_s) {
        return Err(bad(
            "hello.control_period_s",
            format!(
                "must be in [{MIN_CONTROL_PERIOD_S}, {MAX_CONTROL_PERIOD_S}] s, got {}",
                h.control_period_s
            ),
        ));
    }
    if !(h.speed_limit_rad_s.is_finite() && h.speed_limit_rad_s > 0.0) {
        return Err(bad(
            "hello.speed_limit_rad_s",
            format!("must be > 0, got {}", h.speed_limit_rad_s),
        ));
    }
    if h.rest_q_rad.len() != dof || h.rest_q_rad.iter().any(|q| !q.is_finite()) {
        return Err(bad(
            "hello.rest_q_rad",
            format!("{dof} finite values, got {:?}", h.rest_q_rad),
        ));
    }
    // NaN and ±∞ are outside both ranges.
    if !(0.0..=MAX_SETTLE_S).contains(&h.settle_s) {
        return Err(bad(
            "hello.settle_s",
            format!("must be in [0, {MAX_SETTLE_S}] s, got {}", h.settle_s),
        ));
    }
    if !(h.run_margin_s > 0.0 && h.run_margin_s <= MAX_RUN_MARGIN_S) {
        return Err(bad(
            "hello.run_margin_s",
            format!(
                "must be in (0, {MAX_RUN_MARGIN_S}] s, got {}",
                h.run_margin_s
            ),
        ));
    }
    Ok(Arm {
        name: h.arm,
        dof,
        period_s: h.control_period_s,
        speed_limit_rad_s: h.speed_limit_rad_s,
        rest_q_rad: h.rest_q_rad,
        settle_s: h.settle_s,
        run_margin_s: h.run_margin_s,
    })
}

/// Holds the arm's name in the connected set; freed when the arm's task ends.
struct Registered {
    set: Arc<Mutex<HashSet<String>>>,
    arm: String,
}

impl Drop for Registered {
    fn drop(&mut self) {
        if let Ok(mut s) = self.set.lock() {
            s.remove(&self.arm);
        }
    }
}

#[tonic::async_trait]
impl AgentService for Agents {
    type RegisterStream =
        tokio_stream::wrappers::ReceiverStream<Result<pb::AgentInstruction, Status>>;

    async fn register(
        &self,
        request: Request<Streaming<pb::AgentMessage>>,
    ) -> Result<Response<Self::RegisterStream>, Status> {
        let who = principal_of(&request)?;
        let queue = self.queue.clone().ok_or_else(|| {
            Status::failed_precondition(
                "experiments are off on this server (no data directory or database configured)",
            )
        })?;
        let mut inbound = request.into_inner();
        let first = tokio::time::timeout(HEARTBEAT_TIMEOUT, inbound.message())
            .await
            .map_err(|_| Status::deadline_exceeded("hello: none within 5 s"))??;
        let arm = hello(first.and_then(|m| m.msg))?;
        // Before the arm is taken: a refused principal must not lock the arm's own agent out.
        self.arms.may_register(&arm.name, &who).inspect_err(|e| {
            tracing::warn!(arm = %arm.name, principal = %who, reason = e.message(), "agent registration refused");
        })?;
        let registered = {
            let mut set = self
                .connected
                .lock()
                .map_err(|_| Status::internal("the agent registry is poisoned"))?;
            if !set.insert(arm.name.clone()) {
                return Err(Status::already_exists(format!(
                    "hello.arm: an agent for arm '{}' is already connected to this server",
                    arm.name
                )));
            }
            Registered {
                set: self.connected.clone(),
                arm: arm.name.clone(),
            }
        };
        tracing::info!(arm = %arm.name, principal = %who.as_str(), dof = arm.dof, period_s = arm.period_s, "edge agent connected");
        let (tx, rx) = mpsc::channel(16);
        let link = AgentLink::new(inbound, tx, arm.dof);
        self.runtime.spawn(serve_arm(
            queue,
            arm,
            link,
            self.shutdown.clone(),
            self.run_margin,
            registered,
        ));
        Ok(Response::new(tokio_stream::wrappers::ReceiverStream::new(
            rx,
        )))
    }
}
