//! The agent's async side: one session on a `torqued serve`, one Control stream; every state
//! sample the cycle publishes goes out, every torque command that comes back is handed to the
//! cycle (newest wins). On any failure the link is marked down (the cycle then stops the arm:
//! "server lost"), and it reconnects with exponential backoff (0.1 s doubling to 5 s),
//! re-attaching the same session while the server still has it. A resumed link never re-arms:
//! only an operator does.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::task::Poll;
use std::time::{Duration, Instant};

use super::{Shared, TorqueCommand};
use crate::client::{Client, ClientConfig, ClientError};
use crate::edge_config::EdgeConfig;
use crate::model::MAX_JOINTS;
use crate::proto::v1 as pb;
use crate::trajectory::Case;

/// How the link opens its session.
#[derive(Debug, Clone)]
pub struct LinkConfig {
    pub client: ClientConfig,
    pub request: pb::CreateSessionRequest,
    /// Joints the samples carry.
    pub dof: usize,
    /// Send velocities (full feedback) or let the server estimate them.
    pub send_velocity: bool,
}

impl LinkConfig {
    /// From the agent's config: the `paper-arm` model on the server, DFONTSM-STA with the
    /// config's gain preset, the cycle's period, the envelope's torque limits, deadlines of 1.5
    /// periods, and the config's trajectory (`hold`: the first sample's position).
    pub fn from_edge(c: &EdgeConfig, client: ClientConfig) -> Self {
        let period_s = f64::from(c.cycle_ms) * 1e-3;
        let mut request = crate::client::preset_request(&c.gains);
        request.control_period_s = period_s;
        request.deadline_offset_s = 1.5 * period_s;
        let full = c.feedback == crate::canopen::busload::Feedback::Full;
        request.velocity_source = if full {
            pb::VelocitySource::Client
        } else {
            pb::VelocitySource::Estimated
        } as i32;
        request.torque_limits_nm = c.envelope.torque_limit_nm[..c.joints.len()].to_vec();
        request.initial_trajectory = Case::preset(&c.trajectory).and_then(|case| {
            let sine = match case.trajectory {
                crate::trajectory::Trajectory::Sinusoid(s) => s,
                _ => return None,
            };
            Some(pb::Trajectory {
                kind: Some(pb::trajectory::Kind::Sinusoid(pb::Sinusoid {
                    joints: sine
                        .joints()
                        .iter()
                        .map(|j| pb::SineJoint {
                            amplitude_rad: j.amplitude_rad,
                            frequency_hz: j.frequency_hz,
                            phase_rad: j.phase_rad,
                            offset_rad: j.offset_rad,
                        })
                        .collect(),
                })),
            })
        });
        Self {
            client,
            request,
            dof: c.joints.len(),
            send_velocity: full,
        }
    }
}

/// Runs until the shared shutdown flag: connect, create or re-attach, stream, reconnect.
pub async fn run(cfg: LinkConfig, shared: Arc<Shared>) {
    let mut session_id: Option<String> = None;
    let mut backoff = Duration::from_millis(100);
    while !shared.shutdown.load(Ordering::Acquire) {
        let started = Instant::now();
        let result = one_session(&cfg, &shared, &mut session_id).await;
        shared.link_up.store(false, Ordering::Release);
        if shared.shutdown.load(Ordering::Acquire) {
            break;
        }
        match result {
            Ok(()) => tracing::warn!("server ended the Control stream; reconnecting"),
            Err(e) => tracing::warn!(error = %e, "server link lost; reconnecting"),
        }
        shared.stats.reconnects.fetch_add(1, Ordering::Relaxed);
        if started.elapsed() > Duration::from_secs(10) {
            backoff = Duration::from_millis(100);
        }
        tokio::time::sleep(backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(5));
    }
}

/// Resolves when the cycle has published a state newer than `seen`.
async fn next_state(shared: &Shared, seen: u64) -> u64 {
    std::future::poll_fn(|cx| {
        shared.state_waker.register(cx.waker());
        let v = shared.state.version();
        if v != seen {
            Poll::Ready(v)
        } else {
            Poll::Pending
        }
    })
    .await
}

async fn shutdown_requested(shared: &Shared) {
    while !shared.shutdown.load(Ordering::Acquire) {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

async fn one_session(
    cfg: &LinkConfig,
    shared: &Shared,
    session_id: &mut Option<String>,
) -> Result<(), ClientError> {
    let mut client = Client::connect(&cfg.client).await?;
    let id = match session_id.clone() {
        Some(id) if client.get_session(&id).await.is_ok() => id,
        _ => {
            let created = client.create_session(cfg.request.clone()).await?;
            for w in &created.warnings {
                tracing::warn!(warning = %w, "session");
            }
            let id = created.session.map(|s| s.id).unwrap_or_default();
            tracing::info!(session = %id, "session created");
            *session_id = Some(id.clone());
            id
        }
    };
    let stream = client.open(&id).await?;
    let (tx, mut inbound) = stream.split();
    shared.link_up.store(true, Ordering::Release);
    tracing::info!(session = %id, "Control stream attached");
    let mut seen = shared.state.version();
    // When each sample went out, by seq modulo the ring (for the round-trip histogram).
    let mut sent_at = [None::<(u64, Instant)>; 64];
    let n = cfg.dof;
    loop {
        tokio::select! {
            v = next_state(shared, seen) => {
                seen = v;
                let Some(s) = shared.latest_state() else { continue };
                let qd: &[f64] = if cfg.send_velocity { &s.qd_rad_s[..n] } else { &[] };
                tx.send_state(s.seq, s.t_s, &s.q_rad[..n], qd).await?;
                sent_at[(s.seq % 64) as usize] = Some((s.seq, Instant::now()));
            }
            msg = inbound.message() => {
                let Some(msg) = msg?.and_then(|m| m.msg) else { return Ok(()) };
                match msg {
                    pb::control_response::Msg::Torque(t) => {
                        if let Some((seq, at)) = sent_at[(t.seq % 64) as usize] {
                            if seq == t.seq {
                                shared.stats.round_trip.observe(at.elapsed());
                            }
                        }
                        let mut tau_nm = [f64::NAN; MAX_JOINTS];
                        for (dst, src) in tau_nm.iter_mut().zip(&t.tau_nm) {
                            *dst = *src;
                        }
                        if t.tau_nm.len() != n {
                            // A command for another arm is no command: leave NaNs, which the
                            // supervisor refuses (stop) rather than guessing.
                            tracing::error!(got = t.tau_nm.len(), want = n, "torque command has the wrong joint count");
                        }
                        shared.publish_command(&TorqueCommand {
                            seq: t.seq,
                            deadline_s: t.deadline_s,
                            tau_nm,
                        });
                    }
                    pb::control_response::Msg::Event(e) => {
                        tracing::warn!(kind = e.kind, field = %e.field, message = %e.message, seq = e.seq, "server event");
                    }
                    pb::control_response::Msg::Attached(_) => {}
                }
            }
            () = shutdown_requested(shared) => return Ok(()),
        }
    }
}
