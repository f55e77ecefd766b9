//! A ControlBatch stream: several sessions driven on one stream, one message of samples per
//! tick and one message of replies back (`torqued.v1.ControlService/ControlBatch`).

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Status, Streaming};

use super::{Client, ClientError};
use crate::wire::proto::v1 as pb;

/// An attached ControlBatch stream.
pub struct BatchStream {
    sender: BatchSender,
    inbound: Streaming<pb::BatchResponse>,
    /// The sessions as they were at the attach, in the attach's order: `BatchSample.session`
    /// indexes this.
    pub sessions: Vec<pb::Session>,
}

/// The sending half of a ControlBatch stream (cheap to clone); dropping every copy ends the
/// client's side.
#[derive(Clone)]
pub struct BatchSender {
    tx: mpsc::Sender<pb::BatchRequest>,
}

impl BatchSender {
    /// Sends any client message.
    pub async fn send(&self, msg: pb::batch_request::Msg) -> Result<(), ClientError> {
        self.tx
            .send(pb::BatchRequest { msg: Some(msg) })
            .await
            .map_err(|_| ClientError::StreamEnded)
    }

    /// Sends one tick's samples; the server answers them in one [`pb::ReplyBatch`].
    pub async fn send_samples(&self, samples: Vec<pb::BatchSample>) -> Result<(), ClientError> {
        self.send(pb::batch_request::Msg::Samples(pb::SampleBatch { samples }))
            .await
    }
}

impl BatchStream {
    /// The two halves, for a sender and a reader that run apart.
    pub fn split(self) -> (BatchSender, Streaming<pb::BatchResponse>) {
        (self.sender, self.inbound)
    }

    /// Sends one tick's samples.
    pub async fn send_samples(&self, samples: Vec<pb::BatchSample>) -> Result<(), ClientError> {
        self.sender.send_samples(samples).await
    }

    /// Replaces or splices the reference trajectory of the session at `session` (its index).
    pub async fn update_trajectory(
        &self,
        session: u32,
        update: pb::TrajectoryUpdate,
    ) -> Result<(), ClientError> {
        self.sender
            .send(pb::batch_request::Msg::Trajectory(
                pb::BatchTrajectoryUpdate {
                    session,
                    update: Some(update),
                },
            ))
            .await
    }

    /// The next batch of replies; `None` when the server ended the stream.
    pub async fn next(&mut self) -> Result<Option<Vec<pb::BatchReply>>, Status> {
        loop {
            match self.inbound.message().await?.and_then(|m| m.msg) {
                None => return Ok(None),
                Some(pb::batch_response::Msg::Replies(r)) => return Ok(Some(r.replies)),
                // A second attach answer is not sent; skipped should a server send one.
                Some(pb::batch_response::Msg::Attached(_)) => continue,
            }
        }
    }

    /// Sends one tick's samples and waits for their replies (one per sample, in order, plus any
    /// trajectory-end events after the torque they belong to).
    pub async fn step(
        &mut self,
        samples: Vec<pb::BatchSample>,
    ) -> Result<Vec<pb::BatchReply>, ClientError> {
        self.send_samples(samples).await?;
        self.next().await?.ok_or(ClientError::StreamEnded)
    }
}

impl Client {
    /// Opens a ControlBatch stream on several sessions (all attached, or none): sends the attach
    /// and waits for its answer.
    pub async fn open_batch(&mut self, session_ids: &[String]) -> Result<BatchStream, ClientError> {
        let (tx, rx) = mpsc::channel(256);
        let attach = pb::BatchRequest {
            msg: Some(pb::batch_request::Msg::Attach(pb::BatchAttach {
                session_ids: session_ids.to_vec(),
            })),
        };
        tx.send(attach)
            .await
            .map_err(|_| ClientError::StreamEnded)?;
        let mut inbound = self
            .raw()
            .control_batch(ReceiverStream::new(rx))
            .await?
            .into_inner();
        match inbound.message().await?.and_then(|m| m.msg) {
            Some(pb::batch_response::Msg::Attached(a)) => Ok(BatchStream {
                sender: BatchSender { tx },
                inbound,
                sessions: a.sessions,
            }),
            Some(other) => Err(ClientError::Unexpected(format!("{other:?}"))),
            None => Err(ClientError::StreamEnded),
        }
    }
}
