//! One attached ControlBatch stream: several sessions, one message of samples in and one message
//! of replies out per tick.
//!
//! Built like [`super::stream`]'s Control stream (the reply stream is the loop: no task or
//! channel between a batch in and its replies out) around the same per-sample work
//! ([`Held::state`]), so a session answers a sample here exactly as it would on its own stream.
//! What a batch saves is the transport's per-message cost (HTTP/2 framing, the codec, the task
//! polls, the socket calls), paid once for every session in it instead of once per session.

use std::sync::Arc;
use std::time::Instant;

use tokio_stream::Stream;
use tonic::{Status, Streaming};

use super::session_message;
use super::stream::{
    empty_message_event, event_message, read, second_attach_event, stopping_status,
    trajectory_end_event, Held, Read, Stepped,
};
use crate::telemetry::Metrics;
use crate::wire::proto::v1 as pb;
use crate::wire::stream_messages::{
    BatchReplyOut, BatchRequestIn, BatchResponseOut, Replies, ReplyOut,
};

/// The most sessions one ControlBatch stream may carry.
pub const MAX_BATCH_SESSIONS: usize = 64;

/// A ControlBatch stream: its sessions and the client's messages.
pub(super) struct BatchAttached {
    batch: HeldBatch,
    metrics: Arc<Metrics>,
    stopping: tokio::sync::watch::Receiver<bool>,
    inbound: Streaming<BatchRequestIn>,
    greeted: bool,
    ended: bool,
}

/// What the stream yields.
pub(super) type Item = Result<BatchResponseOut, Status>;

impl BatchAttached {
    pub(super) fn new(
        batch: HeldBatch,
        metrics: Arc<Metrics>,
        stopping: tokio::sync::watch::Receiver<bool>,
        inbound: Streaming<BatchRequestIn>,
    ) -> Self {
        Self {
            batch,
            metrics,
            stopping,
            inbound,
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

    fn end_with(&mut self, status: Status) -> Option<Item> {
        self.ended = true;
        Some(Err(status))
    }

    /// The next message to send; `None` ends the stream (the sessions are kept for a re-attach).
    async fn next_reply(&mut self) -> Option<Item> {
        if self.ended {
            return None;
        }
        if !self.greeted {
            self.greeted = true;
            return Some(Ok(self.batch.attached_response()));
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
            if let Some(status) = self.batch.closed() {
                return self.end_with(status);
            }
            let received = Instant::now();
            // Read in place: the message gives its buffers back to the pool when dropped.
            let Some(replies) = self.batch.answer(&msg.0) else {
                continue;
            };
            // Per message: a batch's whole, decoded → its replies handed to the transport.
            self.metrics.reply.observe(received.elapsed());
            return Some(Ok(BatchResponseOut::Replies(replies)));
        }
    }
}

/// A batch's sessions, in the order of its attach, and the per-message work both transports
/// share (a ControlBatch stream and a framed batch, [`super::frames`]): the same messages give
/// the same replies, to the bit.
pub(super) struct HeldBatch {
    held: Vec<Held>,
    metrics: Arc<Metrics>,
}

/// Why a batch could not be attached: the status and the field at fault
/// (`attach.session_ids[i]` on a ControlBatch stream, `open.session_ids[i]` on a framed one).
pub(super) struct BatchRefusal {
    pub(super) status: Status,
    pub(super) field: String,
}

impl HeldBatch {
    /// Takes the cores of `ids` with `hold`, all or none: 1 to [`MAX_BATCH_SESSIONS`] distinct
    /// sessions. On a refusal (naming `{prefix}[i]`, the first that could not be held) the cores
    /// already taken go back to the registry as they drop.
    pub(super) fn hold_all(
        ids: &[String],
        prefix: &str,
        metrics: Arc<Metrics>,
        mut hold: impl FnMut(&str) -> Result<Held, Status>,
    ) -> Result<Self, BatchRefusal> {
        if ids.is_empty() || ids.len() > MAX_BATCH_SESSIONS {
            return Err(BatchRefusal {
                status: Status::invalid_argument(format!(
                    "{prefix}: must name 1 to {MAX_BATCH_SESSIONS} sessions, got {}",
                    ids.len()
                )),
                field: prefix.to_string(),
            });
        }
        let mut held = Vec::with_capacity(ids.len());
        for (i, id) in ids.iter().enumerate() {
            let field = format!("{prefix}[{i}]");
            if let Some(j) = ids[..i].iter().position(|earlier| earlier == id) {
                return Err(BatchRefusal {
                    status: Status::invalid_argument(format!(
                        "{field}: session {id} is already named at [{j}]"
                    )),
                    field,
                });
            }
            match hold(id) {
                Ok(h) => held.push(h),
                Err(e) => {
                    return Err(BatchRefusal {
                        status: Status::new(e.code(), format!("{field}: {}", e.message())),
                        field,
                    })
                }
            }
        }
        Ok(Self { held, metrics })
    }

    /// How many sessions the batch carries.
    pub(super) fn len(&self) -> usize {
        self.held.len()
    }

    /// The reply that greets an attached batch: its sessions, in the attach's order.
    pub(super) fn attached_response(&self) -> BatchResponseOut {
        let sessions = self.held.iter().map(|h| session_message(&h.info)).collect();
        BatchResponseOut::Message(pb::BatchResponse {
            msg: Some(pb::batch_response::Msg::Attached(pb::BatchAttached {
                sessions,
            })),
        })
    }

    /// NOT_FOUND naming the first of the sessions that was closed (CloseSession) while the
    /// batch held it, if any: the stream ends with it.
    pub(super) fn closed(&self) -> Option<Status> {
        self.held
            .iter()
            .find(|h| h.is_closed())
            .map(|h| Status::not_found(format!("session {} was closed", h.info.id)))
    }

    /// Answers one client message (not the attach that opened the stream: a second one is
    /// refused); `None` for an accepted trajectory update, which has no answer.
    pub(super) fn answer(&mut self, msg: &pb::BatchRequest) -> Option<Replies> {
        Some(match &msg.msg {
            Some(pb::batch_request::Msg::Samples(batch)) => self.samples(batch),
            Some(pb::batch_request::Msg::Trajectory(u)) => Replies::one(self.update(u)?),
            Some(pb::batch_request::Msg::Attach(_)) => {
                Replies::one(reply_event(0, second_attach_event()))
            }
            None => Replies::one(reply_event(0, empty_message_event())),
        })
    }

    /// One reply per sample, in order (plus a trajectory-end event after a torque that ended
    /// its trajectory).
    fn samples(&mut self, batch: &pb::SampleBatch) -> Replies {
        let mut replies = Replies::new();
        let carried = self.held.len();
        for (i, b) in batch.samples.iter().enumerate() {
            let (Some(held), Some(state)) = (self.held.get_mut(b.session as usize), &b.state)
            else {
                let (reason, field) = if (b.session as usize) < carried {
                    ("missing".to_string(), format!("samples[{i}].state"))
                } else {
                    (
                        format!(
                            "no session {} on this stream (it carries {carried})",
                            b.session
                        ),
                        format!("samples[{i}].session"),
                    )
                };
                self.metrics
                    .samples_rejected
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                let seq = b.state.as_ref().map_or(0, |s| s.seq);
                let e = event_message(pb::EventKind::SampleRejected, reason, field, seq);
                replies.push(reply_event(b.session, e));
                continue;
            };
            // The step histogram times each sample's own step, not the batch so far.
            match held.state(state, Instant::now()) {
                Stepped::Torque { torque, ended } => {
                    replies.push(BatchReplyOut {
                        session: b.session,
                        reply: ReplyOut::Torque(torque),
                    });
                    if ended {
                        replies.push(reply_event(b.session, trajectory_end_event(state.seq)));
                    }
                }
                Stepped::Rejected(e) => replies.push(reply_event(b.session, e)),
            }
        }
        replies
    }

    /// A trajectory update for one of the sessions: `None` when accepted.
    fn update(&mut self, u: &pb::BatchTrajectoryUpdate) -> Option<BatchReplyOut> {
        let Some(held) = self.held.get_mut(u.session as usize) else {
            return Some(reply_event(
                u.session,
                event_message(
                    pb::EventKind::UpdateRejected,
                    format!(
                        "no session {} on this stream (it carries {})",
                        u.session,
                        self.held.len()
                    ),
                    "trajectory.session".into(),
                    0,
                ),
            ));
        };
        let Some(update) = u.update.as_ref() else {
            return Some(reply_event(
                u.session,
                event_message(
                    pb::EventKind::UpdateRejected,
                    "missing".into(),
                    "trajectory.update".into(),
                    0,
                ),
            ));
        };
        held.update(update).map(|e| reply_event(u.session, e))
    }
}

fn reply_event(session: u32, e: pb::Event) -> BatchReplyOut {
    BatchReplyOut {
        session,
        reply: ReplyOut::Event(e),
    }
}
