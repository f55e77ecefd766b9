//! The sessions a server hosts. A session's core is *moved* into the stream task that attaches to
//! it and moved back when the stream ends, so the control path never takes a lock (the registry's
//! mutex is held only for map operations, never across an await).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use tonic::Status;

use crate::control::ControllerKind;
use crate::session::Session;

/// What is known of a session whether or not a stream holds its core.
#[derive(Debug, Clone)]
pub struct SessionInfo {
    pub id: String,
    pub model_name: String,
    pub dof: usize,
    pub kind: ControllerKind,
    pub period_s: f64,
    pub samples: u64,
    pub last_t_s: f64,
    pub attached: bool,
}

struct Slot {
    info: SessionInfo,
    /// `None` while a stream has it.
    core: Option<Box<Session>>,
    /// Set by CloseSession; an attached stream ends at its next message.
    closed: Arc<AtomicBool>,
    /// When the session was created or its last stream ended (`None` while attached).
    idle_since: Option<Instant>,
}

/// The registry with its limit on the number of sessions and the time an unattached session is
/// kept.
pub struct Registry {
    slots: Mutex<HashMap<String, Slot>>,
    max_sessions: usize,
    grace: Duration,
}

fn new_id() -> Result<String, Status> {
    let mut bytes = [0u8; 16];
    getrandom::fill(&mut bytes)
        .map_err(|e| Status::internal(format!("no randomness for a session id: {e}")))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

impl Registry {
    /// `grace`: how long a session without a stream is kept (after its creation or after its
    /// last stream ended) before [`Registry::expire`] frees it.
    pub fn new(max_sessions: usize, grace: Duration) -> Self {
        Self {
            slots: Mutex::new(HashMap::new()),
            max_sessions,
            grace,
        }
    }

    /// Frees every session that has had no stream for longer than the grace period; returns how
    /// many. The server calls it periodically.
    pub fn expire(&self, now: Instant) -> usize {
        let grace = self.grace;
        let mut slots = self.lock();
        let before = slots.len();
        slots.retain(|_, s| {
            s.idle_since
                .is_none_or(|t| now.saturating_duration_since(t) <= grace)
        });
        before - slots.len()
    }

    pub fn grace(&self) -> Duration {
        self.grace
    }

    fn lock(&self) -> MutexGuard<'_, HashMap<String, Slot>> {
        // A panic while holding this lock cannot leave a map half-updated (each operation is one
        // insert or remove), so a poisoned lock is still consistent.
        self.slots.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Adds a session; RESOURCE_EXHAUSTED at the limit.
    pub fn insert(&self, session: Session, model_name: &str) -> Result<SessionInfo, Status> {
        let id = new_id()?;
        let info = SessionInfo {
            id: id.clone(),
            model_name: model_name.to_string(),
            dof: session.dof(),
            kind: session.controller().kind(),
            period_s: session.period_s(),
            samples: 0,
            last_t_s: 0.0,
            attached: false,
        };
        let mut slots = self.lock();
        if slots.len() >= self.max_sessions {
            return Err(Status::resource_exhausted(format!(
                "this server hosts at most {} sessions; close one first",
                self.max_sessions
            )));
        }
        slots.insert(
            id,
            Slot {
                info: info.clone(),
                core: Some(Box::new(session)),
                closed: Arc::new(AtomicBool::new(false)),
                idle_since: Some(Instant::now()),
            },
        );
        Ok(info)
    }

    pub fn get(&self, id: &str) -> Result<SessionInfo, Status> {
        self.lock()
            .get(id)
            .map(|s| s.info.clone())
            .ok_or_else(|| not_found(id))
    }

    pub fn list(&self) -> Vec<SessionInfo> {
        let mut v: Vec<SessionInfo> = self.lock().values().map(|s| s.info.clone()).collect();
        v.sort_by(|a, b| a.id.cmp(&b.id));
        v
    }

    pub fn close(&self, id: &str) -> Result<(), Status> {
        let slot = self.lock().remove(id).ok_or_else(|| not_found(id))?;
        slot.closed.store(true, Ordering::Release);
        Ok(())
    }

    /// Takes a session's core for a stream: NOT_FOUND, or FAILED_PRECONDITION if another stream
    /// has it.
    pub fn attach(&self, id: &str) -> Result<(Box<Session>, SessionInfo, Arc<AtomicBool>), Status> {
        let mut slots = self.lock();
        let slot = slots.get_mut(id).ok_or_else(|| not_found(id))?;
        let core = slot.core.take().ok_or_else(|| {
            Status::failed_precondition(format!(
                "session {id} is already attached to another stream"
            ))
        })?;
        slot.info.attached = true;
        slot.idle_since = None;
        Ok((core, slot.info.clone(), slot.closed.clone()))
    }

    /// Gives a session's core back when its stream ends (dropped if the session was closed).
    pub fn detach(&self, id: &str, core: Box<Session>) {
        if let Some(slot) = self.lock().get_mut(id) {
            slot.info.attached = false;
            slot.info.samples = core.samples();
            slot.info.last_t_s = core.last_t_s().unwrap_or(0.0);
            slot.core = Some(core);
            slot.idle_since = Some(Instant::now());
        }
    }
}

fn not_found(id: &str) -> Status {
    Status::not_found(format!("no session {id}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{ControllerConfig, ControllerGains};
    use crate::model::ArmModel;
    use crate::session::{SessionConfig, VelocitySource};

    fn session() -> Session {
        let gains = ControllerGains::preset(ControllerKind::Fontsm, "paper-sim").unwrap();
        let cfg = SessionConfig::new(
            ArmModel::paper_arm(),
            ControllerConfig::new(gains, 1e-3),
            VelocitySource::Client,
        );
        Session::new(cfg).unwrap().0
    }

    #[test]
    fn unattached_sessions_expire_after_the_grace_period_attached_ones_never() {
        let reg = Registry::new(8, Duration::from_secs(10));
        let idle = reg.insert(session(), "paper-arm").unwrap().id;
        let busy = reg.insert(session(), "paper-arm").unwrap().id;
        let (core, _, _) = reg.attach(&busy).unwrap();
        let t0 = Instant::now();
        assert_eq!(reg.expire(t0 + Duration::from_secs(5)), 0);
        assert_eq!(reg.expire(t0 + Duration::from_secs(11)), 1);
        assert_eq!(reg.get(&idle).unwrap_err().code(), tonic::Code::NotFound);
        assert!(reg.get(&busy).is_ok(), "an attached session never expires");
        // Once its stream ends, the clock starts for it too.
        reg.detach(&busy, core);
        let t1 = Instant::now();
        assert_eq!(reg.expire(t1 + Duration::from_secs(9)), 0);
        assert_eq!(reg.expire(t1 + Duration::from_secs(11)), 1);
        assert!(reg.list().is_empty());
    }
}
