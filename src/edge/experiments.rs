//! The agent's part in remote experiments: it registers its arm with the server's
//! `AgentService` (a Hello, then a heartbeat a second saying whether a run may start) and runs
//! the runs it is assigned, one at a time, through ordinary sessions handed over to the link
//! ([`super::link::Handover`]):
//!
//! 1. **to-start**: a minimum-jerk move from where the arm is to the run's start pose, no
//!    joint faster than `speed_limit_rad_s`, then `settle_s` of hold;
//! 2. **run**: a fresh session with the run's controller and trajectory, recorded for its
//!    duration and streamed back as [`pb::RunSamples`];
//! 3. **to-rest**: a minimum-jerk move to `rest_q_rad`, then `settle_s` of hold; that session
//!    stays on as the idle one.
//!
//! It never arms: a run is only accepted while an operator has armed the arm, and a stop (any
//! fault, the operator) ends the run as failed with the reason. A cancel, or a run that cannot
//! go on, still returns the arm to rest when torque is on.
//!
//! **Timeouts** ([`crate::wire::run_timing`], on the agent's clock and wall time: a limit is
//! passed when both are past it): the way out and the run
//! must end within their plan and `run_margin_s`, or the run is aborted and the arm goes back
//! to rest; the way back within its plan and the same margin, or the arm is quick-stopped where
//! it is. An abort cuts whatever the run was waiting for (a session the server does not create,
//! samples it does not read). While a run is in progress, its way back included, the agent is
//! *busy*: its heartbeats say so and never say ready, so the server sends nothing else.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, oneshot};

use super::link::{Handover, LinkConfig, LinkStream, Recorder, Switched};
use super::{Phase, Shared};
use crate::client::{self, Client};
use crate::edge::config::ExperimentArm;
use crate::safety::Envelope;
use crate::trajectory::RefSample;
use crate::wire::convert;
use crate::wire::proto::v1 as pb;
use crate::wire::run_timing::{back_limit_s, move_duration_s, RunTiming};

/// How often the agent says it is alive (the server gives up after 5 s of silence).
const HEARTBEAT_EVERY: Duration = Duration::from_secs(1);
/// How often a running run reports progress.
const PROGRESS_EVERY: Duration = Duration::from_millis(250);
/// A handed-over stream not taken this long (agent time) after it was due, and this long in
/// wall time, is a link that is down.
const SWITCH_GRACE_S: f64 = 1.0;
const SWITCH_TIMEOUT: Duration = Duration::from_secs(2);
/// How often a run's deadline is looked at (the agent's clock moves at the cycle's pace).
const DEADLINE_POLL: Duration = Duration::from_millis(20);
/// After a stop, how long the session that holds the arm where it is may take to set up.
const HOLD_SESSION_TIMEOUT: Duration = Duration::from_secs(5);

/// What one run needs besides the assignment.
#[derive(Clone)]
pub struct RunContext {
    pub arm: ExperimentArm,
    /// The agent's envelope: no run moves the arm outside it.
    pub envelope: Envelope,
    pub link: LinkConfig,
    pub shared: Arc<Shared>,
    pub handovers: mpsc::Sender<Handover>,
}

/// Registers with the server and serves assignments until the shared shutdown flag; reconnects
/// with backoff (1 s doubling to 30 s).
pub async fn run(ctx: RunContext) {
    let mut backoff = Duration::from_secs(1);
    while !ctx.shared.shutdown.load(Ordering::Acquire) {
        match one_registration(&ctx).await {
            Ok(()) => {
                backoff = Duration::from_secs(1);
                tracing::warn!(arm = %ctx.arm.arm, "the server ended the agent stream; registering again");
            }
            Err(e) => {
                tracing::warn!(arm = %ctx.arm.arm, error = %e, retry_s = backoff.as_secs(), "experiments: cannot register the arm with the server")
            }
        }
        let until = tokio::time::Instant::now() + backoff;
        while tokio::time::Instant::now() < until && !ctx.shared.shutdown.load(Ordering::Acquire) {
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        backoff = (backoff * 2).min(Duration::from_secs(30));
    }
}

/// Armed, torque on, a Control stream up, the cycle thread alive.
pub(crate) fn ready(shared: &Shared) -> bool {
    shared.cycle_fault().is_none()
        && shared.link_up.load(Ordering::Acquire)
        && shared
            .report()
            .is_some_and(|r| matches!(r.phase, Phase::Running))
}

/// What the server is told: ready (never while `busy` with a run, its way back included), the
/// phase, and where the arm of `dof` joints is.
pub(crate) fn heartbeat(shared: &Shared, dof: usize, busy: bool) -> pb::AgentMessage {
    let q_rad = shared
        .latest_state()
        .map(|s| s.q_rad[..dof].to_vec())
        .unwrap_or_default();
    pb::AgentMessage {
        msg: Some(pb::agent_message::Msg::Heartbeat(pb::AgentHeartbeat {
            // Without a state the server could not plan a run's timeout.
            ready: ready(shared) && !busy && !q_rad.is_empty(),
            phase: shared.phase_name().to_string(),
            busy,
            q_rad,
        })),
    }
}

async fn one_registration(ctx: &RunContext) -> Result<(), client::ClientError> {
    let mut agents = client::agents(&ctx.link.client).await?;
    let (out, rx) = mpsc::channel::<pb::AgentMessage>(64);
    let hello = pb::AgentMessage {
        msg: Some(pb::agent_message::Msg::Hello(pb::AgentHello {
            arm: ctx.arm.arm.clone(),
            dof: ctx.link.dof as u32,
            control_period_s: ctx.link.request.control_period_s,
            speed_limit_rad_s: ctx.arm.speed_limit_rad_s,
            rest_q_rad: ctx.arm.rest_q_rad.clone(),
            settle_s: ctx.arm.settle_s,
            run_margin_s: ctx.arm.run_margin_s,
        })),
    };
    out.send(hello)
        .await
        .map_err(|_| client::ClientError::StreamEnded)?;
    let mut inbound = agents
        .register(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await?
        .into_inner();
    tracing::info!(arm = %ctx.arm.arm, "registered with the server for experiments");
    // A heartbeat every second, and at once when readiness changes (so the server never
    // assigns a run to an arm that just stopped).
    let mut tick = tokio::time::interval(Duration::from_millis(50));
    let mut last_beat: Option<(std::time::Instant, (bool, bool))> = None;
    // The run in progress: which it is, its cancel switch (until used) and its task; `busy` is
    // set here when a run is accepted and cleared by the run just before it reports its end
    // (after its way back to rest), so the agent is never ready in between.
    let mut current: Option<(String, u32)> = None;
    let mut cancel: Option<oneshot::Sender<String>> = None;
    let mut task: Option<tokio::task::JoinHandle<()>> = None;
    let busy = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let n = ctx.link.dof;
    let result = loop {
        tokio::select! {
            _ = tick.tick() => {
                if ctx.shared.shutdown.load(Ordering::Acquire) {
                    break Ok(());
                }
                let is_busy = busy.load(Ordering::Acquire);
                let now = (ready(&ctx.shared) && !is_busy, is_busy);
                let due = last_beat.is_none_or(|(at, was)| at.elapsed() >= HEARTBEAT_EVERY || was != now);
                if due {
                    last_beat = Some((std::time::Instant::now(), now));
                    if out.send(heartbeat(&ctx.shared, n, is_busy)).await.is_err() {
                        break Err(client::ClientError::StreamEnded);
                    }
                }
            }
            m = inbound.message() => match m {
                Err(status) => break Err(status.into()),
                Ok(None) => break Ok(()),
                Ok(Some(i)) => match i.msg {
                    Some(pb::agent_instruction::Msg::Run(a)) => {
                        if busy.load(Ordering::Acquire) {
                            let _ = out.send(finished(&a.experiment_id, a.run_index, false, "the agent is already running a run", 0)).await;
                            continue;
                        }
                        tracing::info!(experiment = %a.experiment_id, run = a.run_index, label = %a.label, "experiment run assigned");
                        let (cancel_tx, cancel_rx) = oneshot::channel();
                        busy.store(true, Ordering::Release);
                        current = Some((a.experiment_id.clone(), a.run_index));
                        task = Some(tokio::spawn(run_one(ctx.clone(), a, out.clone(), cancel_rx, busy.clone())));
                        cancel = Some(cancel_tx);
                    }
                    Some(pb::agent_instruction::Msg::Cancel(c)) => {
                        // Only the run this agent is busy with: a late cancel must not end the next.
                        let ours = busy.load(Ordering::Acquire)
                            && current.as_ref().is_some_and(|(id, i)| *id == c.experiment_id && *i == c.run_index);
                        if !ours {
                            tracing::warn!(experiment = %c.experiment_id, run = c.run_index, reason = %c.reason, "a cancel for a run this agent is not running: ignored");
                            continue;
                        }
                        if let Some(switch) = cancel.take() {
                            tracing::info!(experiment = %c.experiment_id, reason = %c.reason, "experiment run cancelled by the server");
                            let _ = switch.send(c.reason);
                        }
                    }
                    None => {}
                },
            },
        }
    };
    // The server is gone: a run in progress ends (the arm goes back to rest if it can).
    if let Some(switch) = cancel.take() {
        let _ = switch.send("the server's agent stream ended".into());
    }
    if let Some(t) = task.take() {
        let _ = t.await;
    }
    result
}

fn finished(id: &str, index: u32, ok: bool, reason: &str, samples: u64) -> pb::AgentMessage {
    pb::AgentMessage {
        msg: Some(pb::agent_message::Msg::Finished(pb::RunFinished {
            experiment_id: id.to_string(),
            run_index: index,
            ok,
            reason: reason.to_string(),
            samples,
        })),
    }
}

/// Why a run phase ended early.
#[derive(Debug)]
enum Abort {
    /// Cancelled (by the server, or its stream ended): the reason.
    Cancelled(String),
    /// Torque is off (a stop, the operator) or the link is down: nothing more can move.
    Stopped(String),
    /// A session could not be opened, or the agent is shutting down.
    Failed(String),
    /// Past its plan and margin: what overran, by the plan.
    TimedOut(String),
}

impl std::fmt::Display for Abort {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Abort::Cancelled(r) => write!(f, "cancelled: {r}"),
            Abort::TimedOut(r) => write!(f, "timed out on the agent: {r}"),
            Abort::Stopped(r) | Abort::Failed(r) => f.write_str(r),
        }
    }
}

/// One assignment, start to rest; always ends with a RunFinished.
async fn run_one(
    ctx: RunContext,
    a: pb::RunAssignment,
    out: mpsc::Sender<pb::AgentMessage>,
    cancel: oneshot::Receiver<String>,
    busy: Arc<std::sync::atomic::AtomicBool>,
) {
    let mut sent = 0u64;
    let result = run_phases(&ctx, &a, &out, cancel, &mut sent).await;
    let msg = match &result {
        Ok(()) => finished(&a.experiment_id, a.run_index, true, "", sent),
        Err(e) => finished(&a.experiment_id, a.run_index, false, &e.to_string(), sent),
    };
    match &result {
        Ok(()) => {
            tracing::info!(experiment = %a.experiment_id, run = a.run_index, samples = sent, "experiment run done")
        }
        Err(e) => {
            tracing::warn!(experiment = %a.experiment_id, run = a.run_index, reason = %e, "experiment run ended early")
        }
    }
    busy.store(false, Ordering::Release);
    // Whether the arm can take the next run, before the end of this one: the server reads them
    // in order.
    let _ = out.send(heartbeat(&ctx.shared, ctx.link.dof, false)).await;
    let _ = out.send(msg).await;
}

/// Samples per second at which a run's trajectory is checked against the envelope (finer than
/// any control rate the agent runs at, so no excursion between two checks goes unseen by more
/// than a millisecond of motion).
const ENVELOPE_CHECK_HZ: f64 = 2000.0;

/// Refuses, naming the joint, the value and the limit, a run whose start pose or trajectory
/// (positions and velocities over the whole run) leaves the envelope. The move to the start
/// pose is a minimum-jerk line between two poses inside the envelope at the arm's speed limit,
/// so it stays inside too.
fn within_envelope(env: &Envelope, a: &pb::RunAssignment, n: usize) -> Result<(), String> {
    for (j, q) in a.start_q_rad.iter().enumerate().take(n) {
        let (lo, hi) = env.position_limits_rad[j];
        if !(lo..=hi).contains(q) {
            return Err(format!(
                "start_q_rad[{j}] = {q} rad is outside joint {j}'s envelope [{lo}, {hi}] rad"
            ));
        }
    }
    let Some(traj) = a.trajectory.as_ref() else {
        return Ok(()); // refused later, with its own reason
    };
    let traj = convert::trajectory(Some(traj), "trajectory").map_err(|e| e.to_string())?;
    if traj.dof() != n {
        return Err(format!(
            "trajectory: {} joints, the arm has {n}",
            traj.dof()
        ));
    }
    let steps = (a.duration_s * ENVELOPE_CHECK_HZ).ceil().min(1e8) as u64;
    let mut r = RefSample::default();
    for k in 0..=steps {
        let t_s = (k as f64 / ENVELOPE_CHECK_HZ).min(a.duration_s);
        traj.sample(t_s, &mut r);
        for j in 0..n {
            let (lo, hi) = env.position_limits_rad[j];
            if !(lo..=hi).contains(&r.q[j]) {
                return Err(format!(
                    "trajectory: joint {j} at t = {t_s:.3} s is at {:.4} rad, outside its envelope [{lo}, {hi}] rad",
                    r.q[j]
                ));
            }
            if r.qd[j].abs() > env.velocity_limit_rad_s[j] {
                return Err(format!(
                    "trajectory: joint {j} at t = {t_s:.3} s moves at {:.4} rad/s, over its envelope's {} rad/s",
                    r.qd[j], env.velocity_limit_rad_s[j]
                ));
            }
        }
    }
    Ok(())
}

/// Why torque cannot go on: the cycle stopped, or the link is down.
fn stopped(shared: &Shared) -> Option<String> {
    if let Some(f) = shared.cycle_fault() {
        return Some(f.to_string());
    }
    if !shared.link_up.load(Ordering::Acquire) {
        return Some("the link to the server is down".into());
    }
    match shared.report().map(|r| r.phase) {
        Some(Phase::Running) => None,
        Some(Phase::Stopped(reason)) => Some(format!("the arm stopped: {reason}")),
        Some(Phase::Disarmed) | Some(Phase::Enabling) | None => Some("the arm is not armed".into()),
    }
}

fn now_q(shared: &Shared, n: usize) -> Option<Vec<f64>> {
    shared.latest_state().map(|s| s.q_rad[..n].to_vec())
}

fn progress(a: &pb::RunAssignment, phase: &str, fraction: f64) -> pb::AgentMessage {
    pb::AgentMessage {
        msg: Some(pb::agent_message::Msg::Progress(pb::RunProgress {
            experiment_id: a.experiment_id.clone(),
            run_index: a.run_index,
            phase: phase.into(),
            fraction,
        })),
    }
}

/// A session of the run: the agent's own settings with the run's model and controller.
fn session_request(
    ctx: &RunContext,
    a: &pb::RunAssignment,
    trajectory: pb::Trajectory,
) -> pb::CreateSessionRequest {
    let mut r = ctx.link.request.clone();
    r.model = a.model.clone();
    r.controller = a.controller.clone();
    r.initial_trajectory = Some(trajectory);
    // The paper's setting, whatever the agent's own session uses: a run is compared with the
    // same spec run on the simulated arm (`closed_loop`, as given), and the moves start where
    // the arm is anyway.
    r.start = pb::SessionStart::AsGiven as i32;
    r
}

/// The run's client to the server, connected the first time it is needed (so a server that does
/// not answer holds up only the phase that waits for it, which its deadline cuts).
async fn connected<'c>(
    ctx: &RunContext,
    slot: &'c mut Option<Client>,
) -> Result<&'c mut Client, Abort> {
    if slot.is_none() {
        let c = Client::connect(&ctx.link.client)
            .await
            .map_err(|e| Abort::Failed(format!("cannot reach the server: {e}")))?;
        *slot = Some(c);
    }
    slot.as_mut()
        .ok_or_else(|| Abort::Failed("no client to the server".into()))
}

/// A phase's limit, `limit_s` from now on both clocks: the agent's (the arm's) and wall time.
struct Limit {
    agent_s: f64,
    wall: tokio::time::Instant,
}

impl Limit {
    fn after(ctx: &RunContext, limit_s: f64) -> Result<Self, Abort> {
        Ok(Self {
            agent_s: check(ctx)? + limit_s,
            wall: tokio::time::Instant::now() + Duration::from_secs_f64(limit_s),
        })
    }

    /// Resolves once both clocks are past the limit. On a real arm they agree; in lockstep the
    /// agent's runs as fast as the server answers, so the waits for the network count many times
    /// over on it, while a loaded machine slows it down: a healthy run overruns on neither.
    async fn passed(&self, shared: &Shared) {
        tokio::time::sleep_until(self.wall).await;
        let mut tick = tokio::time::interval(DEADLINE_POLL);
        loop {
            tick.tick().await;
            if shared.latest_state().is_some_and(|s| s.t_s >= self.agent_s) {
                return;
            }
        }
    }
}

async fn run_phases(
    ctx: &RunContext,
    a: &pb::RunAssignment,
    out: &mpsc::Sender<pb::AgentMessage>,
    mut cancel: oneshot::Receiver<String>,
    sent: &mut u64,
) -> Result<(), Abort> {
    let n = ctx.link.dof;
    if a.start_q_rad.len() != n {
        return Err(Abort::Failed(format!(
            "start_q_rad has {} values for {n} joints",
            a.start_q_rad.len()
        )));
    }
    if !(a.duration_s.is_finite() && a.duration_s > 0.0) {
        return Err(Abort::Failed(format!(
            "duration_s {} is not > 0",
            a.duration_s
        )));
    }
    // Before anything moves: the start pose and the whole run inside the envelope (off the
    // async workers: a long run is a million samples to check).
    let (envelope, assignment) = (ctx.envelope, a.clone());
    tokio::task::spawn_blocking(move || within_envelope(&envelope, &assignment, n))
        .await
        .map_err(|e| Abort::Failed(format!("the envelope check failed: {e}")))?
        .map_err(Abort::Failed)?;
    if let Some(why) = stopped(&ctx.shared) {
        return Err(Abort::Stopped(why));
    }
    // The plan of the way out and the run, and its limit on the agent's clock.
    let from = now_q(&ctx.shared, n).ok_or_else(|| Abort::Stopped("no state yet".into()))?;
    let timing = RunTiming {
        to_start_s: move_duration_s(&from, &a.start_q_rad, ctx.arm.speed_limit_rad_s),
        settle_s: ctx.arm.settle_s,
        run_s: a.duration_s,
        to_rest_s: 0.0, // planned when the way back starts, from where the arm is then
    };
    let limit_s = timing.out_and_run_limit_s(ctx.arm.run_margin_s);
    let limit = Limit::after(ctx, limit_s)?;
    let mut client = None;
    let result = tokio::select! {
        r = out_and_run(ctx, a, out, &from, timing.to_start_s, &mut client, sent) => r,
        abort = cancelled(&mut cancel) => Err(abort),
        () = limit.passed(&ctx.shared) => Err(Abort::TimedOut(format!(
            "the way to the start pose and the run did not end within {limit_s:.3} s ({:.3} s to the start pose, {} s settle, {} s run, a margin of {} s)",
            timing.to_start_s, timing.settle_s, timing.run_s, ctx.arm.run_margin_s
        ))),
    };

    // What timed out may have been waiting on this connection: the way back takes a new one.
    if matches!(result, Err(Abort::TimedOut(_))) {
        client = None;
    }

    // 3. Back to rest, whatever happened, while torque is on; with torque off, a session that
    // holds where the arm is, so a later arm does not resume the run's trajectory.
    let back = if stopped(&ctx.shared).is_none() {
        back_to_rest(ctx, a, &mut client, out).await
    } else {
        Ok(())
    };
    // (a way back that overran quick-stopped the arm)
    let back_timed_out = matches!(back, Err(Abort::TimedOut(_)));
    if back_timed_out {
        client = None;
    }
    if stopped(&ctx.shared).is_some() || back_timed_out {
        hold_where_it_is(ctx, &mut client).await;
    }
    match (result, back) {
        (Ok(()), back) => back,
        (Err(Abort::TimedOut(why)), Ok(())) => {
            Err(Abort::TimedOut(format!("{why}; the arm went back to rest")))
        }
        (Err(e), Ok(())) => Err(e),
        (Err(e), Err(back)) => Err(Abort::Failed(format!("{e}; then {back}"))),
    }
}

/// The way out and the run (phases 1 and 2): the move to the start pose and its hold, then the
/// run, recorded and streamed back.
async fn out_and_run(
    ctx: &RunContext,
    a: &pb::RunAssignment,
    out: &mpsc::Sender<pb::AgentMessage>,
    from: &[f64],
    to_start_s: f64,
    slot: &mut Option<Client>,
    sent: &mut u64,
) -> Result<(), Abort> {
    let n = ctx.link.dof;
    // Whole-run fractions: the moves count for a tenth each.
    // 1. To the start pose.
    let to_start = session_request(ctx, a, min_jerk(from, &a.start_q_rad, to_start_s));
    let now = f64::NEG_INFINITY;
    let client = connected(ctx, slot).await?;
    let rx = hand_over(client, ctx, to_start, None, now, false).await?;
    let s1 = switch(ctx, rx, now, &mut |_| {}).await?;
    close(client, s1.replaced).await;

    // 2. The run, recorded: its session takes over at the sample that ends the hold, so
    // when it starts does not depend on how fast this task is.
    let traj = a
        .trajectory
        .clone()
        .ok_or_else(|| Abort::Failed("the assignment has no trajectory".into()))?;
    let (chunks_tx, mut chunks) = mpsc::channel::<pb::RunSamples>(64);
    let recorder = Recorder::new(n, a.duration_s, chunks_tx);
    let hold_s = to_start_s + ctx.arm.settle_s;
    let at = s1.t0_s + hold_s;
    let request = session_request(ctx, a, traj);
    let rx = hand_over(client, ctx, request, Some(recorder), at, false).await?;
    let s2 = switch(ctx, rx, at, &mut |t| {
        let f = ((t - s1.t0_s) / hold_s).clamp(0.0, 1.0);
        let _ = out.try_send(progress(a, "to-start", 0.1 * f));
    })
    .await?;
    close(client, s2.replaced).await;
    let mut tick = tokio::time::interval(PROGRESS_EVERY);
    let mut last_t = f64::NEG_INFINITY;
    loop {
        tokio::select! {
            c = chunks.recv() => match c {
                Some(mut c) => {
                    last_t = c.t_s.last().copied().unwrap_or(last_t);
                    c.experiment_id.clone_from(&a.experiment_id);
                    c.run_index = a.run_index;
                    *sent += c.t_s.len() as u64;
                    let m = pb::AgentMessage { msg: Some(pb::agent_message::Msg::Samples(c)) };
                    out.send(m).await.map_err(|_| Abort::Cancelled("the server's agent stream ended".into()))?;
                }
                // The recorder passed the run's duration (complete), or the link dropped it.
                None if last_t >= a.duration_s - 1.5 * ctx.link.request.control_period_s => break,
                None => {
                    let why = stopped(&ctx.shared).unwrap_or_else(|| "the link lost the run's stream".into());
                    return Err(Abort::Stopped(format!("{why} (recorded up to {last_t:.3} s of {} s)", a.duration_s)));
                }
            },
            _ = tick.tick() => {
                let t = check(ctx)? - s2.t0_s;
                let _ = out.try_send(progress(a, "run", 0.1 + 0.8 * (t / a.duration_s).clamp(0.0, 1.0)));
            }
        }
    }
    Ok(())
}

/// The way back (phase 3): the move to rest and its hold, within their plan and the margin;
/// past them, a quick stop where the arm is.
async fn back_to_rest(
    ctx: &RunContext,
    a: &pb::RunAssignment,
    slot: &mut Option<Client>,
    out: &mpsc::Sender<pb::AgentMessage>,
) -> Result<(), Abort> {
    let n = ctx.link.dof;
    let from = now_q(&ctx.shared, n).ok_or_else(|| Abort::Stopped("no state".into()))?;
    let to_rest_s = move_duration_s(&from, &ctx.arm.rest_q_rad, ctx.arm.speed_limit_rad_s);
    let limit_s = back_limit_s(to_rest_s, ctx.arm.settle_s, ctx.arm.run_margin_s);
    let limit = Limit::after(ctx, limit_s)?;
    let mut report = |f: f64| {
        let _ = out.try_send(progress(a, "to-rest", 0.9 + 0.1 * f));
    };
    tokio::select! {
        r = to_rest(ctx, a, slot, &from, to_rest_s, &mut report) => r,
        () = limit.passed(&ctx.shared) => {
            ctx.shared.request_stop();
            Err(Abort::TimedOut(format!(
                "the way back to rest did not end within {limit_s:.3} s ({to_rest_s:.3} s to rest, {} s settle, a margin of {} s): the arm was quick-stopped where it is",
                ctx.arm.settle_s, ctx.arm.run_margin_s
            )))
        }
    }
}

async fn to_rest(
    ctx: &RunContext,
    a: &pb::RunAssignment,
    slot: &mut Option<Client>,
    from: &[f64],
    to_rest_s: f64,
    progress: &mut (dyn FnMut(f64) + Send),
) -> Result<(), Abort> {
    let now = f64::NEG_INFINITY;
    let request = session_request(ctx, a, min_jerk(from, &ctx.arm.rest_q_rad, to_rest_s));
    let client = connected(ctx, slot).await?;
    // The idle session from now on: a reconnect may re-attach it.
    let rx = hand_over(client, ctx, request, None, now, true).await?;
    // A cancel cannot cut the way back short.
    let s3 = switch(ctx, rx, now, &mut |_| {}).await?;
    close(client, s3.replaced).await;
    hold_until(ctx, s3.t0_s, to_rest_s + ctx.arm.settle_s, progress).await
}

/// With torque off, a session that holds where the arm is becomes the idle one, so the next arm
/// does not resume a run's trajectory (bounded: the server may be what failed).
async fn hold_where_it_is(ctx: &RunContext, slot: &mut Option<Client>) {
    let mut hold = ctx.link.request.clone();
    hold.initial_trajectory = None;
    let now = f64::NEG_INFINITY;
    let held = tokio::time::timeout(HOLD_SESSION_TIMEOUT, async {
        let client = connected(ctx, slot).await?;
        let rx = hand_over(client, ctx, hold, None, now, true).await?;
        let s = switch(ctx, rx, now, &mut |_| {}).await?;
        close(client, s.replaced).await;
        Ok::<(), Abort>(())
    })
    .await;
    match held {
        Ok(Ok(())) => {}
        Ok(Err(e)) => tracing::warn!(error = %e, "after a stopped run: no hold session"),
        Err(_) => tracing::warn!(
            "after a stopped run: no hold session within {} s",
            HOLD_SESSION_TIMEOUT.as_secs()
        ),
    }
}

fn min_jerk(from: &[f64], to: &[f64], duration_s: f64) -> pb::Trajectory {
    pb::Trajectory {
        kind: Some(pb::trajectory::Kind::MinimumJerk(pb::MinimumJerk {
            from_rad: from.to_vec(),
            to_rad: to.to_vec(),
            start_s: 0.0,
            duration_s,
        })),
    }
}

/// Creates a session, attaches it and hands it to the link (to take over at `at_s`); the
/// receiver hears when it did.
async fn hand_over(
    client: &mut Client,
    ctx: &RunContext,
    request: pb::CreateSessionRequest,
    recorder: Option<Recorder>,
    at_s: f64,
    reattach: bool,
) -> Result<oneshot::Receiver<Switched>, Abort> {
    let created = client.create_session(request).await.map_err(|s| {
        Abort::Failed(format!(
            "the server refused the run's session: {}",
            s.message()
        ))
    })?;
    let id = created.session.map(|s| s.id).unwrap_or_default();
    let stream = LinkStream::open(&ctx.link, client, &id)
        .await
        .map_err(|e| Abort::Failed(format!("attaching the run's session: {e}")))?;
    let (started, switched) = oneshot::channel();
    ctx.handovers
        .send(Handover {
            session_id: id.clone(),
            stream,
            at_s,
            reattach,
            recorder,
            started,
        })
        .await
        .map_err(|_| Abort::Failed("the link is gone".into()))?;
    Ok(switched)
}

/// Waits for the link to take a handed-over stream (due at `at_s`), reporting the agent's
/// clock meanwhile; ends early on a stop, or when the link has not switched `SWITCH_GRACE_S` of
/// agent time after it was due (a link that went down drops it).
async fn switch(
    ctx: &RunContext,
    mut switched: oneshot::Receiver<Switched>,
    at_s: f64,
    progress: &mut (dyn FnMut(f64) + Send),
) -> Result<Switched, Abort> {
    let due = at_s.max(check(ctx)?);
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    let mut last = std::time::Instant::now();
    let started = std::time::Instant::now();
    loop {
        tokio::select! {
            s = &mut switched => {
                return s.map_err(|_| Abort::Stopped("the link dropped the run's session".into()));
            }
            _ = tick.tick() => {}
        }
        let t = check(ctx)?;
        if t > due + SWITCH_GRACE_S && started.elapsed() > SWITCH_TIMEOUT {
            return Err(Abort::Stopped(format!(
                "the link did not take the run's session (due at {due:.3} s, now {t:.3} s)"
            )));
        }
        if last.elapsed() >= PROGRESS_EVERY {
            last = std::time::Instant::now();
            progress(t);
        }
    }
}

async fn close(client: &mut Client, id: Option<String>) {
    if let Some(id) = id {
        if let Err(e) = client.close_session(&id).await {
            tracing::debug!(session = %id, error = %e.message(), "closing a replaced session");
        }
    }
}

/// The agent's clock now, unless the agent is shutting down or torque cannot go on.
fn check(ctx: &RunContext) -> Result<f64, Abort> {
    if ctx.shared.shutdown.load(Ordering::Acquire) {
        return Err(Abort::Failed("the agent is shutting down".into()));
    }
    if let Some(why) = stopped(&ctx.shared) {
        return Err(Abort::Stopped(why));
    }
    Ok(ctx.shared.latest_state().map_or(0.0, |s| s.t_s))
}

/// Resolves when the run is cancelled.
async fn cancelled(cancel: &mut oneshot::Receiver<String>) -> Abort {
    Abort::Cancelled(
        cancel
            .await
            .unwrap_or_else(|_| "the agent stream ended".into()),
    )
}

/// Waits until the stream's clock (agent clock minus `t0_s`) reaches `until_s`, reporting the
/// fraction done; ends early on a stop (nothing cancels a move back to rest).
async fn hold_until(
    ctx: &RunContext,
    t0_s: f64,
    until_s: f64,
    progress: &mut (dyn FnMut(f64) + Send),
) -> Result<(), Abort> {
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    let mut last = std::time::Instant::now();
    loop {
        tick.tick().await;
        let t = check(ctx)? - t0_s;
        if last.elapsed() >= PROGRESS_EVERY {
            last = std::time::Instant::now();
            progress((t / until_s).clamp(0.0, 1.0));
        }
        if t >= until_s {
            return Ok(());
        }
    }
}
