//! The framed phase (`--unix`): each stream's sessions, created over gRPC, are driven over the
//! server's Unix socket by a blocking thread of its own ([`torqued::client::frames`]), ticked by
//! the same pacing thread and schedule as every other phase. One session per stream — the
//! framed Control stream, the transport a co-located client uses instead of gRPC — or, with
//! `--batch`, a framed batch per connection carrying its sessions (the ControlBatch stream
//! without HTTP/2). Against the same run's Unix-socket floor, whose client threads it mirrors.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::sync::mpsc;
use torqued::client::frames::{FramedBatch, FramedStream};
use torqued::wire::proto::v1 as pb;

use super::report::Phase;
use super::streams::{batch_samples, sample, threaded_phase, StreamResult};

/// What a framed phase needs: the server's socket, its process (for the CPU figures) and the
/// sessions to drive, a list per stream (one each unless `batch`).
pub(super) struct FramedPlan {
    pub(super) socket: PathBuf,
    pub(super) token: Option<String>,
    pub(super) server_pid: Option<String>,
    pub(super) streams: Vec<Vec<String>>,
    pub(super) batch: bool,
}

/// How long a framed stream waits for an answer before it counts the rest lost.
const ANSWER_LIMIT: Duration = Duration::from_secs(2);

/// One stream: wait for the tick, send the sample, read until its answer (a torque or a
/// refusal; a trajectory-end event in between is skipped), record the RTT.
fn framed_stream(
    mut s: FramedStream,
    epoch: Instant,
    period: Duration,
    mut ticks: mpsc::UnboundedReceiver<u64>,
) -> Result<StreamResult> {
    let mut r = StreamResult::new();
    let period_s = period.as_secs_f64();
    'ticks: while let Some(k) = ticks.blocking_recv() {
        let (t, q, qd) = sample(k, period_s);
        let t0 = epoch.elapsed();
        if s.send_state(k, t, &q, &qd).is_err() {
            break;
        }
        let seq = loop {
            match s.message() {
                Ok(pb::control_response::Msg::Torque(tq)) => break tq.seq,
                Ok(pb::control_response::Msg::Event(e))
                    if e.kind == pb::EventKind::SampleRejected as i32 =>
                {
                    r.rejected += 1;
                    continue 'ticks;
                }
                Ok(_) => continue,
                Err(_) => break 'ticks,
            }
        };
        let rtt_ns = (epoch.elapsed() - t0).as_nanos().max(1) as u64;
        if seq != k {
            r.reordered += 1;
        }
        r.answered(rtt_ns, 1, period)?;
    }
    Ok(r)
}

/// One framed batch: wait for the tick, send one message with a sample per session, read its
/// replies, record the RTT once for each sample answered with a torque (as the ControlBatch
/// phase does).
fn framed_batch(
    mut b: FramedBatch,
    epoch: Instant,
    period: Duration,
    mut ticks: mpsc::UnboundedReceiver<u64>,
) -> Result<StreamResult> {
    let mut r = StreamResult::new();
    let period_s = period.as_secs_f64();
    let sessions = b.sessions.len();
    while let Some(k) = ticks.blocking_recv() {
        let msg = pb::BatchRequest {
            msg: Some(pb::batch_request::Msg::Samples(pb::SampleBatch {
                samples: batch_samples(sessions, k, period_s),
            })),
        };
        let t0 = epoch.elapsed();
        let Ok(replies) = b.step(&msg) else {
            break;
        };
        let rtt_ns = (epoch.elapsed() - t0).as_nanos().max(1) as u64;
        let (mut accepted, mut reordered) = (0, false);
        for reply in &replies.replies {
            match &reply.reply {
                Some(pb::batch_reply::Reply::Torque(t)) => {
                    accepted += 1;
                    reordered |= t.seq != k;
                }
                Some(pb::batch_reply::Reply::Event(e))
                    if e.kind == pb::EventKind::SampleRejected as i32 =>
                {
                    r.rejected += 1;
                }
                _ => {}
            }
        }
        if reordered {
            r.reordered += 1;
        }
        if accepted > 0 {
            r.answered(rtt_ns, accepted, period)?;
        }
    }
    Ok(r)
}

/// One framed phase: `n` ticks on each of the plan's streams.
pub(super) fn phase(plan: &FramedPlan, n: u64, period: Duration) -> Result<Phase> {
    let socket = Path::new(&plan.socket);
    let token = plan.token.as_deref();
    let pid = plan.server_pid.as_deref();
    if plan.batch {
        let mut streams = Vec::with_capacity(plan.streams.len());
        for ids in &plan.streams {
            let b = FramedBatch::open(socket, token, ids, Some(ANSWER_LIMIT))
                .with_context(|| format!("opening a framed batch of {} sessions", ids.len()))?;
            streams.push((b, ids.len() as u64));
        }
        return threaded_phase(streams, n, period, pid, framed_batch);
    }
    let mut streams = Vec::with_capacity(plan.streams.len());
    for id in plan.streams.iter().flatten() {
        let s = FramedStream::open(socket, token, id, Some(ANSWER_LIMIT))
            .with_context(|| format!("opening a framed stream on session {id}"))?;
        streams.push((s, 1));
    }
    threaded_phase(streams, n, period, pid, framed_stream)
}
