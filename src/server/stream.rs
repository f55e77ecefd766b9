//! One attached Control stream: the loop read → step → reply, for one session; and [`Held`], a
//! session's core while any stream (this one or a [`super::batch_stream`]) holds it.
//!
//! The reply stream *is* the loop: each poll by the transport reads the next client message,
//! steps the controller and yields the answer. No task or channel sits between the inbound
//! messages and the replies, so a sample costs no extra task wake-up. The session's core lives in
//! the stream's state and goes back to the registry when the stream ends or is dropped (client
//! gone, connection broken, server stopping), by [`Held`]'s `Drop`.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use tokio_stream::Stream;
use tonic::{Status, Streaming};

use super::registry::{Registry, SessionInfo};
use super::session_message;
use crate::session::{Command, Session, StateSample};
use crate::telemetry::Metrics;
use crate::wire::convert;
use crate::wire::proto::v1 as pb;
use crate::wire::stream_messages::{ControlRequestIn, ControlResponseOut, TorqueOut};

/// A session's core while a stream holds it, given back to the registry when dropped; and the
/// per-sample work every stream kind shares (validate, step, count).
pub(super) struct Held {
    /// `Some` until dropped.
    core: Option<Box<Session>>,
    pub(super) info: SessionInfo,
    registry: Arc<Registry>,
    closed: Arc<AtomicBool>,
    metrics: Arc<Metrics>,
    /// The last step's output, overwritten by the next (no allocation per sample).
    cmd: Command,
}

impl Drop for Held {
    fn drop(&mut self) {
        self.metrics
            .streams_attached
            .fetch_sub(1, Ordering::Relaxed);
        if let Some(core) = self.core.take() {
            tracing::info!(
                session = %self.info.id, samples = core.samples(),
                "stream ended; session kept for a re-attach"
            );
            self.registry.detach(&self.info.id, core);
        }
    }
}

/// What one state sample gave.
// The torque is held inline on purpose: boxing it would allocate once per sample.
#[allow(clippy::large_enum_variant)]
pub(super) enum Stepped {
    /// The torque; `ended` when the trajectory ended at this sample (an event follows).
    Torque { torque: TorqueOut, ended: bool },
    /// The sample was refused (a SAMPLE_REJECTED event); the session is unchanged.
    Rejected(pb::Event),
}

impl Held {
    /// Takes a core the registry handed out (`Registry::attach`).
    pub(super) fn new(
        core: Box<Session>,
        info: SessionInfo,
        closed: Arc<AtomicBool>,
        registry: Arc<Registry>,
        metrics: Arc<Metrics>,
    ) -> Self {
        metrics.streams_attached.fetch_add(1, Ordering::Relaxed);
        Self {
            core: Some(core),
            info,
            registry,
            closed,
            metrics,
            cmd: Command::default(),
        }
    }

    /// Whether the session was closed (CloseSession) while the stream held it.
    pub(super) fn is_closed(&self) -> bool {
        self.closed.load(Ordering::Acquire)
    }

    /// One state sample: a torque, or a rejection that changed nothing.
    pub(super) fn state(&mut self, s: &pb::StateSample, received: Instant) -> Stepped {
        let Some(core) = self.core.as_mut() else {
            return Stepped::Rejected(event_message(
                pb::EventKind::SampleRejected,
                "internal: the session's core is gone".into(),
                String::new(),
                s.seq,
            ));
        };
        let sample = StateSample {
            seq: s.seq,
            t_s: s.t_s,
            q_rad: &s.q_rad,
            qd_rad_s: &s.qd_rad_s,
            restart: s.restart,
        };
        let cmd = &mut self.cmd;
        let stepped = core.step(&sample, cmd);
        self.metrics.step.observe(received.elapsed());
        match stepped {
            Ok(()) => {
                self.metrics.samples.fetch_add(1, Ordering::Relaxed);
                Stepped::Torque {
                    torque: TorqueOut::new(cmd, core.dof()),
                    ended: cmd.trajectory_ended,
                }
            }
            Err(r) => {
                self.metrics
                    .samples_rejected
                    .fetch_add(1, Ordering::Relaxed);
                tracing::debug!(
                    session = %self.info.id, seq = s.seq, field = %r.field, reason = %r.reason,
                    "sample rejected"
                );
                Stepped::Rejected(event_message(
                    pb::EventKind::SampleRejected,
                    r.reason,
                    r.field,
                    s.seq,
                ))
            }
        }
    }

    /// A trajectory update: `None` when accepted (no reply), else the rejection event.
    pub(super) fn update(&mut self, u: &pb::TrajectoryUpdate) -> Option<pb::Event> {
        let core = self.core.as_mut()?;
        let result = convert::trajectory(u.trajectory.as_ref(), "trajectory")
            .and_then(|t| convert::update_mode(u).map(|m| (t, m)))
            .map_err(|e| (String::new(), e.to_string()))
            .and_then(|(t, m)| {
                core.update_trajectory(t, m)
                    .map_err(|r| (r.field, r.reason))
            });
        match result {
            Ok(()) => {
                self.metrics
                    .updates_accepted
                    .fetch_add(1, Ordering::Relaxed);
                tracing::debug!(session = %self.info.id, "trajectory updated");
                None
            }
            Err((field, reason)) => {
                self.metrics
                    .updates_rejected
                    .fetch_add(1, Ordering::Relaxed);
                tracing::debug!(
                    session = %self.info.id, field = %field, reason = %reason,
                    "trajectory update rejected"
                );
                Some(event_message(
                    pb::EventKind::UpdateRejected,
                    reason,
                    field,
                    0,
                ))
            }
        }
    }
}

/// The event a sample whose trajectory ended is followed by.
pub(super) fn trajectory_end_event(seq: u64) -> pb::Event {
    event_message(
        pb::EventKind::TrajectoryEnd,
        "the trajectory ended; holding its last point".into(),
        String::new(),
        seq,
    )
}

/// The refusal of an attach on a stream that is already attached.
pub(super) fn second_attach_event() -> pb::Event {
    event_message(
        pb::EventKind::UpdateRejected,
        "already attached; a stream attaches once".into(),
        "attach".into(),
        0,
    )
}

/// The refusal of a message with nothing in it.
pub(super) fn empty_message_event() -> pb::Event {
    event_message(
        pb::EventKind::UpdateRejected,
        "empty message".into(),
        "msg".into(),
        0,
    )
}

pub(super) fn event_message(
    kind: pb::EventKind,
    message: String,
    field: String,
    seq: u64,
) -> pb::Event {
    pb::Event {
        kind: kind as i32,
        message,
        field,
        seq,
    }
}

/// What a stream's next read gave.
pub(super) enum Read<T> {
    Message(T),
    /// The client finished or the connection broke.
    Ended,
    /// The server is stopping.
    Stopping,
}

/// The next client message, unless the stream ends or the server stops first.
pub(super) async fn read<T: prost::Message + Default>(
    inbound: &mut Streaming<T>,
    stopping: &mut tokio::sync::watch::Receiver<bool>,
) -> Read<T> {
    tokio::select! {
        m = inbound.message() => match m {
            Ok(Some(m)) => Read::Message(m),
            Ok(None) | Err(_) => Read::Ended,
        },
        _ = stopping.wait_for(|stop| *stop) => Read::Stopping,
    }
}

/// How a stream ends when the server stops.
pub(super) fn stopping_status() -> Status {
    Status::unavailable("the server is shutting down")
}

/// A Control stream's session.
pub(super) struct Attached {
    held: Held,
    metrics: Arc<Metrics>,
    stopping: tokio::sync::watch::Receiver<bool>,
    inbound: Streaming<ControlRequestIn>,
    /// A reply owed before the next message is read (the trajectory-end event after its torque).
    pending: Option<ControlResponseOut>,
    greeted: bool,
    ended: bool,
}

/// What the stream yields.
pub(super) type Item = Result<ControlResponseOut, Status>;

impl Attached {
    pub(super) fn new(
        held: Held,
        metrics: Arc<Metrics>,
        stopping: tokio::sync::watch::Receiver<bool>,
        inbound: Streaming<ControlRequestIn>,
    ) -> Self {
        Self {
            held,
            metrics,
            stopping,
            inbound,
            pending: None,
            greeted: false,
            ended: false,
        }
    }

    /// The reply stream.
    pub(super) fn into_stream(self) -> impl Stream<Item = Item> + Send {
        futures_util::stream::unfold(self, |mut s| async move {
            let item = s.next_reply().await?;
            Some((item, s))
        })
    }

    /// Ends the stream with an error (counted by `server::errors` from the trailers).
    fn end_with(&mut self, status: Status) -> Option<Item> {
        self.ended = true;
        Some(Err(status))
    }

    /// The next thing to send; `None` ends the stream (the client finished or the connection
    /// broke: the session is kept for a re-attach).
    async fn next_reply(&mut self) -> Option<Item> {
        if let Some(p) = self.pending.take() {
            return Some(Ok(p));
        }
        if self.ended {
            return None;
        }
        if !self.greeted {
            self.greeted = true;
            // `Registry::attach` has already marked the info attached.
            return Some(Ok(self.held.attached_response()));
        }
        loop {
            let msg = match read(&mut self.inbound, &mut self.stopping).await {
                Read::Message(m) => m,
                Read::Stopping => return self.end_with(stopping_status()),
                Read::Ended => {
                    self.ended = true;
                    return None;
                }
            };
            if self.held.is_closed() {
                return self.end_with(Status::not_found("the session was closed"));
            }
            let received = Instant::now();
            // Read in place: the message gives its buffers back to the pool when dropped.
            let reply = match self.held.control(&msg.0, received) {
                Answer::Nothing => continue,
                Answer::One(reply) => reply,
                Answer::Two(reply, then) => {
                    self.pending = Some(then);
                    reply
                }
            };
            self.metrics.reply.observe(received.elapsed());
            return Some(Ok(reply));
        }
    }
}

/// What one Control message is answered with, on either transport (a Control stream or a
/// framed one, [`super::frames`]).
// The torque is held inline on purpose: boxing it would allocate once per sample.
#[allow(clippy::large_enum_variant)]
pub(super) enum Answer {
    /// An accepted trajectory update: no reply.
    Nothing,
    One(ControlResponseOut),
    /// A torque and the trajectory-end event that follows it.
    Two(ControlResponseOut, ControlResponseOut),
}

impl Held {
    /// Answers one Control message (not the attach that opened the stream: a second one is
    /// refused).
    pub(super) fn control(&mut self, msg: &pb::ControlRequest, received: Instant) -> Answer {
        match &msg.msg {
            Some(pb::control_request::Msg::State(s)) => match self.state(s, received) {
                Stepped::Torque { torque, ended } => {
                    let torque = ControlResponseOut::Torque(torque);
                    if ended {
                        Answer::Two(torque, event_response(trajectory_end_event(s.seq)))
                    } else {
                        Answer::One(torque)
                    }
                }
                Stepped::Rejected(e) => Answer::One(event_response(e)),
            },
            Some(pb::control_request::Msg::Trajectory(u)) => match self.update(u) {
                None => Answer::Nothing,
                Some(rejection) => Answer::One(event_response(rejection)),
            },
            Some(pb::control_request::Msg::Attach(_)) => {
                Answer::One(event_response(second_attach_event()))
            }
            None => Answer::One(event_response(empty_message_event())),
        }
    }

    /// The reply that greets an attached stream.
    pub(super) fn attached_response(&self) -> ControlResponseOut {
        ControlResponseOut::Message(pb::ControlResponse {
            msg: Some(pb::control_response::Msg::Attached(pb::Attached {
                session: Some(session_message(&self.info)),
            })),
        })
    }
}

fn event_response(e: pb::Event) -> ControlResponseOut {
    ControlResponseOut::Message(pb::ControlResponse {
        msg: Some(pb::control_response::Msg::Event(e)),
    })
}
