//! PDO configuration by SDO (CiA 301); the EPOS4 CST layout is in [`crate::epos4::cst`].
//!
//! Configuring one PDO (CiA 301): disable it (COB-ID bit 31 set), clear its mapping (sub 0 = 0),
//! write the entries, set the entry count, set the transmission type, enable it. Every PDO the
//! agent does not use is disabled, so that a drive's defaults cannot put frames on the bus.
//!
//! ```
//! use torqued_canopen::canopen::{NodeId, pdo::{Direction, MapEntry, PdoConfig, SdoWrite}};
//! let p = PdoConfig { direction: Direction::Rpdo, n: 1, node: NodeId::new(1).unwrap(),
//!                     entries: vec![MapEntry::of((0x6040, 0), 16)], transmission_type: 1 };
//! let w = p.sdo_writes();
//! assert_eq!(w[0], SdoWrite::u32(0x1400, 1, 0x8000_0201)); // disabled first
//! assert_eq!(w.last(), Some(&SdoWrite::u32(0x1400, 1, 0x0000_0201))); // enabled last
//! ```

use super::{cob, NodeId};

/// CiA 301 communication and mapping parameters: RPDO n at 0x1400 / 0x1600 + n − 1, TPDO n at
/// 0x1800 / 0x1A00 + n − 1.
pub const RPDO_COMM_BASE: u16 = 0x1400;
pub const RPDO_MAP_BASE: u16 = 0x1600;
pub const TPDO_COMM_BASE: u16 = 0x1800;
pub const TPDO_MAP_BASE: u16 = 0x1A00;

/// One object mapped into a PDO.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MapEntry {
    pub index: u16,
    pub sub: u8,
    pub bits: u8,
}

impl MapEntry {
    /// `o` is an (index, sub-index) pair.
    pub const fn of(o: (u16, u8), bits: u8) -> Self {
        Self {
            index: o.0,
            sub: o.1,
            bits,
        }
    }

    /// The mapping parameter value: index << 16 | sub << 8 | bits.
    pub fn encode(self) -> u32 {
        (u32::from(self.index) << 16) | (u32::from(self.sub) << 8) | u32::from(self.bits)
    }
}

/// Receive (master → drive) or transmit (drive → master).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    Rpdo,
    Tpdo,
}

/// One PDO's configuration: `entries` empty means disabled.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PdoConfig {
    pub direction: Direction,
    /// 1..=4.
    pub n: u8,
    pub node: NodeId,
    pub entries: Vec<MapEntry>,
    /// 1 = synchronous, every SYNC (RPDO: applied at the next SYNC).
    pub transmission_type: u8,
}

pub use super::sdo::SdoWrite;

/// Bit 31 of a PDO COB-ID: the PDO does not exist (is disabled).
pub const COB_INVALID: u32 = 0x8000_0000;

impl PdoConfig {
    pub fn cob_id(&self) -> u16 {
        let i = usize::from(self.n - 1);
        let base = match self.direction {
            Direction::Rpdo => cob::RPDO[i],
            Direction::Tpdo => cob::TPDO[i],
        };
        base + u16::from(self.node.get())
    }

    pub fn comm_index(&self) -> u16 {
        let base = match self.direction {
            Direction::Rpdo => RPDO_COMM_BASE,
            Direction::Tpdo => TPDO_COMM_BASE,
        };
        base + u16::from(self.n - 1)
    }

    fn map_index(&self) -> u16 {
        let base = match self.direction {
            Direction::Rpdo => RPDO_MAP_BASE,
            Direction::Tpdo => TPDO_MAP_BASE,
        };
        base + u16::from(self.n - 1)
    }

    /// Payload bytes.
    pub fn bytes(&self) -> usize {
        self.entries.iter().map(|e| usize::from(e.bits) / 8).sum()
    }

    /// The SDO writes that configure it: disable, map, set type, enable (or just disable).
    pub fn sdo_writes(&self) -> Vec<SdoWrite> {
        let cob = u32::from(self.cob_id());
        let (comm, map) = (self.comm_index(), self.map_index());
        let mut w = vec![SdoWrite::u32(comm, 1, cob | COB_INVALID)];
        if self.entries.is_empty() {
            return w;
        }
        w.push(SdoWrite::u8(map, 0, 0));
        for (k, e) in self.entries.iter().enumerate() {
            w.push(SdoWrite::u32(map, k as u8 + 1, e.encode()));
        }
        w.push(SdoWrite::u8(map, 0, self.entries.len() as u8));
        w.push(SdoWrite::u8(comm, 2, self.transmission_type));
        w.push(SdoWrite::u32(comm, 1, cob));
        w
    }
}

/// All eight PDOs of one drive.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    pub pdos: Vec<PdoConfig>,
}

impl Layout {
    pub fn sdo_writes(&self) -> Vec<SdoWrite> {
        self.pdos.iter().flat_map(PdoConfig::sdo_writes).collect()
    }
}
