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

use super::report::{histogram, Phase};
use super::server_child::cpu_s_of;
use super::streams::{pace, sample, StreamResult};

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
    let mut r = StreamResult {
        rtt: histogram(),
        received: 0,
        late: 0,
        reordered: 0,
        rejected: 0,
    };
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
        let rtt = (epoch.elapsed() - t0).as_nanos().max(1) as u64;
        if seq != k {
            r.reordered += 1;
        }
        r.rtt.record(rtt).context("recording an RTT")?;
        if rtt > period.as_nanos() as u64 {
            r.late += 1;
        }
        r.received += 1;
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
    let epoch = Instant::now();
    let mut ticks = Vec::with_capacity(streams.len());
    let workers: Vec<_> = streams
        .into_iter()
        .map(|s| {
            let (tx, rx) = mpsc::unbounded_channel();
            ticks.push(tx);
            std::thread::spawn(move || framed_stream(s, epoch, period, rx))
        })
        .collect();
    let start = Instant::now() + Duration::from_millis(5);
    let server_cpu = || plan.server_pid.as_deref().and_then(cpu_s_of);
    let (cpu0, own0) = (server_cpu(), cpu_s_of("self"));
    pace(start, period, n, ticks);
    let mut total = Phase::empty();
    for w in workers {
        let r = w
            .join()
            .map_err(|_| anyhow::anyhow!("a framed stream thread panicked"))??;
        total.add(&r, n)?;
    }
    total.elapsed = start.elapsed();
    total.server_cpu_s = server_cpu().zip(cpu0).map(|(b, a)| b - a);
    total.own_cpu_s = cpu_s_of("self").zip(own0).map(|(b, a)| b - a);
    Ok(total)
}
