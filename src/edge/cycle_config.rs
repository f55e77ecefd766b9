//! What the cycle thread needs from the agent's config ([`EdgeConfig`]), derived once before
//! the bring-up: the period, the joints and their envelope, and the watchdog times that follow
//! from the drives' heartbeat settings.
//!
//! Its own type, not the `EdgeConfig`, so the bring-up, the cycle and their tests see only the
//! settings that shape a cycle (no server URL, token or transport), and the derived times are
//! computed in one place.

use std::time::Duration;

use crate::canopen::NodeId;
use crate::edge::config::{EdgeConfig, JointConfig};
use crate::epos4::cst::Feedback;
use crate::epos4::DriveSetup;
use crate::safety::Envelope;

/// What the cycle needs from the config.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleConfig {
    pub period: Duration,
    pub agent_node: NodeId,
    pub joints: Vec<JointConfig>,
    pub envelope: Envelope,
    pub max_misses: u32,
    /// A drive that leaves a mapped TPDO unanswered for more than this many consecutive cycles
    /// has lost its feedback.
    pub feedback_timeout_cycles: u32,
    pub feedback: Feedback,
    pub setup: DriveSetup,
    /// A drive whose heartbeat is older than this has failed.
    pub drive_heartbeat_timeout: Duration,
    /// The agent's own heartbeat period (a fraction of the drives' consumer timeout).
    pub own_heartbeat_period: Duration,
    pub enable_timeout: Duration,
    pub lockstep: bool,
    pub arm_on_start: bool,
}

impl CycleConfig {
    pub fn from_edge(c: &EdgeConfig) -> Self {
        let period = Duration::from_millis(u64::from(c.cycle_ms));
        Self {
            period,
            agent_node: c.agent_node,
            joints: c.joints.clone(),
            envelope: c.envelope,
            max_misses: c.max_misses,
            feedback_timeout_cycles: c.feedback_timeout_cycles,
            feedback: c.feedback,
            setup: c.setup,
            drive_heartbeat_timeout: Duration::from_millis(
                3 * u64::from(c.setup.heartbeat_period_ms),
            )
            .max(3 * period),
            own_heartbeat_period: Duration::from_millis(
                (u64::from(c.setup.heartbeat_timeout_ms) / 4).max(1),
            )
            .max(period),
            enable_timeout: Duration::from_millis(u64::from(c.enable_timeout_ms)),
            lockstep: c.lockstep,
            arm_on_start: c.arm_on_start,
        }
    }
}
