//! CANopen (CiA 301) master-side protocol, without I/O: frames, COB-IDs, NMT, heartbeat, EMCY,
//! the SDO client ([`sdo`]), PDO configuration ([`pdo`]), the slcan codec ([`slcan`]) and the
//! bus-load arithmetic ([`busload`]). Nothing here knows a particular drive: the EPOS4's objects,
//! error names and PDO layout are in [`crate::epos4`], which builds on this. Transports (SocketCAN,
//! slcan, the simulator) move [`CanFrame`]s; everything here is a pure function of frames and an
//! injected time, so it is tested without a bus.
//!
//! ```
//! use torqued_canopen::canopen::{CanFrame, Nmt, NodeId, Message};
//! let node = NodeId::new(3).unwrap();
//! let start = Nmt::Start.frame(Some(node));
//! assert_eq!((start.id(), start.data()), (0x000, &[0x01, 3][..]));
//! let boot = CanFrame::new(0x703, &[0x00]).unwrap();
//! assert_eq!(Message::parse(&boot), Message::Heartbeat { node, state: torqued_canopen::canopen::NmtState::BootUp });
//! ```

pub mod busload;
pub mod pdo;
pub mod sdo;
pub mod slcan;

/// A CANopen node id, 1..=127.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(u8);

impl NodeId {
    pub fn new(id: u8) -> Result<Self, FrameError> {
        if (1..=127).contains(&id) {
            Ok(Self(id))
        } else {
            Err(FrameError::NodeId(id))
        }
    }

    pub fn get(self) -> u8 {
        self.0
    }
}

impl std::fmt::Display for NodeId {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "node {}", self.0)
    }
}

/// A frame that cannot exist.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum FrameError {
    #[error("CAN id {0:#x} is not an 11-bit standard id")]
    Id(u16),
    #[error("{0} data bytes: a classic CAN frame carries at most 8")]
    Length(usize),
    #[error("node id {0}: must be in 1..=127")]
    NodeId(u8),
}

/// A classic CAN data frame with an 11-bit id (CANopen uses no others).
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    id: u16,
    len: u8,
    data: [u8; 8],
}

impl std::fmt::Debug for CanFrame {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:03X}#", self.id)?;
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

impl CanFrame {
    pub fn new(id: u16, data: &[u8]) -> Result<Self, FrameError> {
        if id > 0x7FF {
            return Err(FrameError::Id(id));
        }
        if data.len() > 8 {
            return Err(FrameError::Length(data.len()));
        }
        let mut d = [0u8; 8];
        d[..data.len()].copy_from_slice(data);
        Ok(Self {
            id,
            len: data.len() as u8,
            data: d,
        })
    }

    /// For callers that built `id` and `data` from constants and node ids (always valid).
    pub(crate) fn build(id: u16, data: &[u8]) -> Self {
        debug_assert!(id <= 0x7FF && data.len() <= 8);
        let mut d = [0u8; 8];
        let n = data.len().min(8);
        d[..n].copy_from_slice(&data[..n]);
        Self {
            id: id & 0x7FF,
            len: n as u8,
            data: d,
        }
    }

    pub fn id(&self) -> u16 {
        self.id
    }

    pub fn data(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }
}

/// Function codes: the COB-ID is the code plus the node id (for the node-specific ones).
pub mod cob {
    pub const NMT: u16 = 0x000;
    pub const SYNC: u16 = 0x080;
    pub const EMCY: u16 = 0x080;
    pub const TPDO: [u16; 4] = [0x180, 0x280, 0x380, 0x480];
    pub const RPDO: [u16; 4] = [0x200, 0x300, 0x400, 0x500];
    /// Server → client (the drive's answers).
    pub const SDO_TX: u16 = 0x580;
    /// Client → server (the master's requests).
    pub const SDO_RX: u16 = 0x600;
    pub const HEARTBEAT: u16 = 0x700;
}

/// NMT commands, sent by the master on COB-ID 0.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Nmt {
    Start,
    Stop,
    PreOperational,
    ResetNode,
    ResetCommunication,
}

impl Nmt {
    pub fn code(self) -> u8 {
        match self {
            Nmt::Start => 0x01,
            Nmt::Stop => 0x02,
            Nmt::PreOperational => 0x80,
            Nmt::ResetNode => 0x81,
            Nmt::ResetCommunication => 0x82,
        }
    }

    /// The command to one node, or to all (`None`, node byte 0).
    pub fn frame(self, node: Option<NodeId>) -> CanFrame {
        CanFrame::build(cob::NMT, &[self.code(), node.map_or(0, NodeId::get)])
    }
}

/// A node's NMT state as its heartbeat reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NmtState {
    BootUp,
    Stopped,
    Operational,
    PreOperational,
    Unknown(u8),
}

impl NmtState {
    pub fn from_byte(b: u8) -> Self {
        match b & 0x7F {
            0x00 => NmtState::BootUp,
            0x04 => NmtState::Stopped,
            0x05 => NmtState::Operational,
            0x7F => NmtState::PreOperational,
            other => NmtState::Unknown(other),
        }
    }

    pub fn byte(self) -> u8 {
        match self {
            NmtState::BootUp => 0x00,
            NmtState::Stopped => 0x04,
            NmtState::Operational => 0x05,
            NmtState::PreOperational => 0x7F,
            NmtState::Unknown(b) => b,
        }
    }
}

/// An emergency message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Emcy {
    /// The CiA 301 / device error code (0 = error reset).
    pub code: u16,
    /// Object 0x1001 at the time.
    pub register: u8,
    /// Manufacturer-specific bytes.
    pub vendor: [u8; 5],
}

impl Emcy {
    pub fn frame(&self, node: NodeId) -> CanFrame {
        let c = self.code.to_le_bytes();
        let v = self.vendor;
        CanFrame::build(
            cob::EMCY + u16::from(node.get()),
            &[c[0], c[1], self.register, v[0], v[1], v[2], v[3], v[4]],
        )
    }
}

/// SYNC, produced by the master each cycle (no counter).
pub fn sync_frame() -> CanFrame {
    CanFrame::build(cob::SYNC, &[])
}

/// The master's own heartbeat (it is a node too; drives consume it through 0x1016).
pub fn heartbeat_frame(node: NodeId, state: NmtState) -> CanFrame {
    CanFrame::build(cob::HEARTBEAT + u16::from(node.get()), &[state.byte()])
}

/// What a received frame is, by its COB-ID.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Message {
    Nmt {
        command: u8,
        node: u8,
    },
    Sync,
    Emcy {
        node: NodeId,
        emcy: Emcy,
    },
    /// TPDO n (1..=4) of a node: the drive's cyclic feedback.
    Tpdo {
        node: NodeId,
        n: u8,
        frame: CanFrame,
    },
    /// RPDO n (1..=4) to a node (seen on the bus; the master sends these).
    Rpdo {
        node: NodeId,
        n: u8,
        frame: CanFrame,
    },
    /// An SDO answer from a node's server.
    SdoResponse {
        node: NodeId,
        frame: CanFrame,
    },
    /// An SDO request to a node's server.
    SdoRequest {
        node: NodeId,
        frame: CanFrame,
    },
    Heartbeat {
        node: NodeId,
        state: NmtState,
    },
    /// Anything else, or a known COB-ID with the wrong length.
    Other(CanFrame),
}

impl Message {
    pub fn parse(f: &CanFrame) -> Message {
        let id = f.id();
        let node = NodeId::new((id & 0x7F) as u8);
        let d = f.data();
        match (id & 0x780, node) {
            (0x000, _) if id == 0 && d.len() == 2 => Message::Nmt {
                command: d[0],
                node: d[1],
            },
            (0x080, _) if id == cob::SYNC && d.len() <= 1 => Message::Sync,
            (0x080, Ok(node)) if d.len() == 8 => Message::Emcy {
                node,
                emcy: Emcy {
                    code: u16::from_le_bytes([d[0], d[1]]),
                    register: d[2],
                    vendor: [d[3], d[4], d[5], d[6], d[7]],
                },
            },
            (base, Ok(node)) if cob::TPDO.contains(&base) => Message::Tpdo {
                node,
                n: (cob::TPDO.iter().position(|&b| b == base).unwrap_or(0) + 1) as u8,
                frame: *f,
            },
            (base, Ok(node)) if cob::RPDO.contains(&base) => Message::Rpdo {
                node,
                n: (cob::RPDO.iter().position(|&b| b == base).unwrap_or(0) + 1) as u8,
                frame: *f,
            },
            (cob::SDO_TX, Ok(node)) if d.len() == 8 => Message::SdoResponse { node, frame: *f },
            (cob::SDO_RX, Ok(node)) if d.len() == 8 => Message::SdoRequest { node, frame: *f },
            (cob::HEARTBEAT, Ok(node)) if d.len() == 1 => Message::Heartbeat {
                node,
                state: NmtState::from_byte(d[0]),
            },
            _ => Message::Other(*f),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node(n: u8) -> NodeId {
        NodeId::new(n).unwrap()
    }

    #[test]
    fn frames_refuse_what_classic_can_cannot_carry() {
        assert_eq!(CanFrame::new(0x800, &[]), Err(FrameError::Id(0x800)));
        assert_eq!(CanFrame::new(0x7FF, &[0; 9]), Err(FrameError::Length(9)));
        assert_eq!(NodeId::new(0), Err(FrameError::NodeId(0)));
        assert_eq!(NodeId::new(128), Err(FrameError::NodeId(128)));
        let f = CanFrame::new(0x7FF, &[1, 2, 3]).unwrap();
        assert_eq!((f.id(), f.data()), (0x7FF, &[1, 2, 3][..]));
        assert_eq!(format!("{f:?}"), "7FF#010203");
    }

    #[test]
    fn nmt_commands_and_heartbeats() {
        let all = Nmt::ResetCommunication.frame(None);
        assert_eq!((all.id(), all.data()), (0, &[0x82, 0][..]));
        assert_eq!(Nmt::PreOperational.frame(Some(node(5))).data(), &[0x80, 5]);
        assert_eq!(
            Message::parse(&Nmt::Stop.frame(Some(node(9)))),
            Message::Nmt {
                command: 0x02,
                node: 9
            }
        );
        for s in [
            NmtState::BootUp,
            NmtState::Stopped,
            NmtState::Operational,
            NmtState::PreOperational,
        ] {
            let hb = heartbeat_frame(node(127), s);
            assert_eq!(hb.id(), 0x77F);
            assert_eq!(
                Message::parse(&hb),
                Message::Heartbeat {
                    node: node(127),
                    state: s
                }
            );
        }
        // The toggle bit (bit 7) of node guarding is ignored.
        assert_eq!(NmtState::from_byte(0x85), NmtState::Operational);
    }

    #[test]
    fn emcy_round_trips_and_is_named() {
        let e = Emcy {
            code: 0x8611,
            register: 0x80,
            vendor: [1, 2, 3, 4, 5],
        };
        let f = e.frame(node(2));
        assert_eq!(f.id(), 0x082);
        assert_eq!(f.data(), &[0x11, 0x86, 0x80, 1, 2, 3, 4, 5]);
        let Message::Emcy { node: n, emcy } = Message::parse(&f) else {
            panic!("{f:?}");
        };
        assert_eq!((n, emcy), (node(2), e));
    }

    #[test]
    fn cob_ids_are_classified() {
        assert_eq!(Message::parse(&sync_frame()), Message::Sync);
        let tpdo2 = CanFrame::new(0x283, &[0; 8]).unwrap();
        assert!(matches!(Message::parse(&tpdo2), Message::Tpdo { n: 2, .. }));
        let rpdo1 = CanFrame::new(0x201, &[0; 4]).unwrap();
        assert!(matches!(Message::parse(&rpdo1), Message::Rpdo { n: 1, .. }));
        let sdo = CanFrame::new(0x581, &[0x60, 0, 0, 0, 0, 0, 0, 0]).unwrap();
        assert!(matches!(Message::parse(&sdo), Message::SdoResponse { .. }));
        // Wrong lengths are not mistaken for the message.
        let short_sdo = CanFrame::new(0x581, &[0x60]).unwrap();
        assert!(matches!(Message::parse(&short_sdo), Message::Other(_)));
        let long_hb = CanFrame::new(0x701, &[5, 5]).unwrap();
        assert!(matches!(Message::parse(&long_hb), Message::Other(_)));
    }
}
