//! The sessions a server hosts. A session's core is *moved* into the stream task that attaches to
//! it and moved back when the stream ends, so the control path never takes a lock (the registry's
//! mutex is held only for map operations, never across an await).

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};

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
}

/// The registry with its limit on the number of sessions.
pub struct Registry {
    slots: Mutex<HashMap<String, Slot>>,
    max_sessions: usize,
}

fn new_id() -> Result<String, Status> {
    let mut bytes = [0u8; 16];
    getrandom::fill(&mut bytes)
        .map_err(|e| Status::internal(format!("no randomness for a session id: {e}")))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

impl Registry {
    pub fn new(max_sessions: usize) -> Self {
        Self {
            slots: Mutex::new(HashMap::new()),
            max_sessions,
        }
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
        Ok((core, slot.info.clone(), slot.closed.clone()))
    }

    /// Gives a session's core back when its stream ends (dropped if the session was closed).
    pub fn detach(&self, id: &str, core: Box<Session>) {
        if let Some(slot) = self.lock().get_mut(id) {
            slot.info.attached = false;
            slot.info.samples = core.samples();
            slot.info.last_t_s = core.last_t_s().unwrap_or(0.0);
            slot.core = Some(core);
        }
    }
}

fn not_found(id: &str) -> Status {
    Status::not_found(format!("no session {id}"))
}
