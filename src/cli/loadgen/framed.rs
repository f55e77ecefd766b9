//! The framed Control stream's phase (`--unix`, one session per stream): each stream's session,
//! created over gRPC, is driven over the server's Unix socket by a blocking thread of its own
//! ([`torqued::client::frames`]), ticked by the same pacing thread and schedule as every other
//! phase. The transport a co-located client uses instead of gRPC, against the same run's
//! Unix-socket floor, whose client threads it mirrors.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use tokio::sync::mpsc;
use torqued::client::frames::FramedStream;
use torqued::wire::proto::v1 as pb;

use super::report::Phase;
use super::streams::{sample, threaded_phase, StreamResult};

/// What a framed phase needs: the server's socket, its process (for the CPU figures) and the
/// sessions to drive, one per stream.
pub(super) struct FramedPlan {
    pub(super) socket: PathBuf,
    pub(super) token: Option<String>,
    pub(super) server_pid: Option<String>,
    pub(super) sessions: Vec<String>,
}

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

/// One framed phase: `n` ticks on each of the plan's sessions.
pub(super) fn phase(plan: &FramedPlan, n: u64, period: Duration) -> Result<Phase> {
    let mut streams = Vec::with_capacity(plan.sessions.len());
    for id in &plan.sessions {
        let s = FramedStream::open(
            Path::new(&plan.socket),
            plan.token.as_deref(),
            id,
            Some(Duration::from_secs(2)),
        )
        .with_context(|| format!("opening a framed stream on session {id}"))?;
        streams.push(s);
    }
    threaded_phase(
        streams,
        n,
        period,
        plan.server_pid.as_deref(),
        framed_stream,
    )
}
