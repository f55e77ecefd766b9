//! The cyclic exchange with an EPOS4 in cyclic synchronous torque (CST): the PDO layout and
//! the payloads.
//!
//! ```
//! use torqued_canopen::canopen::{pdo::SdoWrite, NodeId};
//! use torqued_canopen::epos4::cst::{layout, Feedback};
//! let writes = layout(NodeId::new(1).unwrap(), Feedback::Full).sdo_writes();
//! assert_eq!(writes[0], SdoWrite::u32(0x1400, 1, 0x8000_0201)); // RPDO1 disabled first
//!
//! use torqued_canopen::epos4::cst::cycle_load;
//! let load = cycle_load(4, Feedback::Full);
//! assert_eq!(load.bits_per_cycle(), 1355);
//! assert!((load.fraction(1000.0, 1_000_000.0) - 1.355).abs() < 1e-12); // 4 drives at 1 kHz do not fit
//! ```

use super::object;
use crate::canopen::busload::CycleLoad;
use crate::canopen::pdo::{Direction, Layout, MapEntry, PdoConfig};
use crate::canopen::{cob, CanFrame, NodeId};

/// What each drive reports every cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Feedback {
    /// Statusword + position (one 6-byte TPDO); velocity is estimated by the server.
    Minimal,
    /// Statusword + position, then velocity + torque (two 6-byte TPDOs).
    Full,
}

/// The frames of one CST cycle on a bus of `drives` EPOS4s: SYNC, then per drive one 4-byte
/// RPDO (controlword + target torque) and its TPDOs (the sizes [`layout`] maps).
pub fn cycle_load(drives: usize, feedback: Feedback) -> CycleLoad {
    let mut frames = vec![("SYNC".to_string(), 0)];
    for d in 1..=drives {
        frames.push((format!("drive {d} RPDO1 (controlword + target torque)"), 4));
        frames.push((format!("drive {d} TPDO1 (statusword + position)"), 6));
        if feedback == Feedback::Full {
            frames.push((format!("drive {d} TPDO2 (velocity + torque)"), 6));
        }
    }
    CycleLoad::from_frames(frames)
}

/// The agent's layout for CST: RPDO1 = controlword + target torque; TPDO1 = statusword +
/// position actual; with full feedback TPDO2 = velocity actual + torque actual. All others
/// disabled.
pub fn layout(node: NodeId, feedback: Feedback) -> Layout {
    let pdo = |direction, n, entries: Vec<MapEntry>| PdoConfig {
        direction,
        n,
        node,
        entries,
        transmission_type: 1,
    };
    let tpdo2 = match feedback {
        Feedback::Full => vec![
            MapEntry::of(object::VELOCITY_ACTUAL, 32),
            MapEntry::of(object::TORQUE_ACTUAL, 16),
        ],
        Feedback::Minimal => vec![],
    };
    Layout {
        pdos: vec![
            pdo(
                Direction::Rpdo,
                1,
                vec![
                    MapEntry::of(object::CONTROLWORD, 16),
                    MapEntry::of(object::TARGET_TORQUE, 16),
                ],
            ),
            pdo(Direction::Rpdo, 2, vec![]),
            pdo(Direction::Rpdo, 3, vec![]),
            pdo(Direction::Rpdo, 4, vec![]),
            pdo(
                Direction::Tpdo,
                1,
                vec![
                    MapEntry::of(object::STATUSWORD, 16),
                    MapEntry::of(object::POSITION_ACTUAL, 32),
                ],
            ),
            pdo(Direction::Tpdo, 2, tpdo2),
            pdo(Direction::Tpdo, 3, vec![]),
            pdo(Direction::Tpdo, 4, vec![]),
        ],
    }
}

/// The RPDO1 frame: controlword, target torque (per mille).
pub fn rpdo1(node: NodeId, controlword: u16, target_torque_per_mille: i16) -> CanFrame {
    let c = controlword.to_le_bytes();
    let t = target_torque_per_mille.to_le_bytes();
    CanFrame::build(
        cob::RPDO[0] + u16::from(node.get()),
        &[c[0], c[1], t[0], t[1]],
    )
}

/// TPDO1: statusword and position actual (increments); `None` if the length is wrong.
pub fn decode_tpdo1(f: &CanFrame) -> Option<(u16, i32)> {
    let d: [u8; 6] = f.data().try_into().ok()?;
    Some((
        u16::from_le_bytes([d[0], d[1]]),
        i32::from_le_bytes([d[2], d[3], d[4], d[5]]),
    ))
}

/// TPDO2: velocity actual (rpm) and torque actual (per mille); `None` if the length is wrong.
pub fn decode_tpdo2(f: &CanFrame) -> Option<(i32, i16)> {
    let d: [u8; 6] = f.data().try_into().ok()?;
    Some((
        i32::from_le_bytes([d[0], d[1], d[2], d[3]]),
        i16::from_le_bytes([d[4], d[5]]),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::canopen::busload::Verdict;
    use crate::canopen::pdo::{SdoWrite, COB_INVALID};

    fn node() -> NodeId {
        NodeId::new(3).unwrap()
    }

    #[test]
    fn a_mapped_pdo_is_disabled_mapped_typed_then_enabled() {
        let layout = layout(node(), Feedback::Full);
        let rpdo1 = layout.pdos[0].sdo_writes();
        let expect = [
            SdoWrite::u32(0x1400, 1, 0x8000_0203),
            SdoWrite::u8(0x1600, 0, 0),
            SdoWrite::u32(0x1600, 1, 0x6040_0010),
            SdoWrite::u32(0x1600, 2, 0x6071_0010),
            SdoWrite::u8(0x1600, 0, 2),
            SdoWrite::u8(0x1400, 2, 1),
            SdoWrite::u32(0x1400, 1, 0x0000_0203),
        ];
        assert_eq!(rpdo1, expect);
        let tpdo2 = layout.pdos[5].sdo_writes();
        assert_eq!(tpdo2[0], SdoWrite::u32(0x1801, 1, 0x8000_0283));
        assert_eq!(tpdo2[2], SdoWrite::u32(0x1A01, 1, 0x606C_0020));
        assert_eq!(tpdo2[3], SdoWrite::u32(0x1A01, 2, 0x6077_0010));
        assert_eq!(tpdo2.last(), Some(&SdoWrite::u32(0x1801, 1, 0x0000_0283)));
    }

    #[test]
    fn unused_pdos_are_only_disabled_and_payloads_match_the_bus_load_model() {
        for feedback in [Feedback::Full, Feedback::Minimal] {
            let layout = layout(node(), feedback);
            assert_eq!(layout.pdos.len(), 8);
            for p in &layout.pdos {
                if p.entries.is_empty() {
                    assert_eq!(
                        p.sdo_writes(),
                        vec![SdoWrite::u32(
                            p.comm_index(),
                            1,
                            u32::from(p.cob_id()) | COB_INVALID
                        )]
                    );
                }
                assert!(p.bytes() <= 8, "a PDO carries at most 64 bits");
            }
            // The same frames and sizes as cycle_load: RPDO 4 bytes, TPDOs 6 bytes.
            let used: Vec<usize> = layout
                .pdos
                .iter()
                .map(PdoConfig::bytes)
                .filter(|&b| b > 0)
                .collect();
            let want = match feedback {
                Feedback::Full => vec![4, 6, 6],
                Feedback::Minimal => vec![4, 6],
            };
            assert_eq!(used, want);
        }
    }

    #[test]
    fn cyclic_payloads_round_trip() {
        let f = rpdo1(node(), 0x000F, -1234);
        assert_eq!(f.id(), 0x203);
        assert_eq!(f.data(), &[0x0F, 0x00, 0x2E, 0xFB]);
        let t1 = CanFrame::new(0x183, &[0x37, 0x12, 0x78, 0x56, 0x34, 0x82]).unwrap();
        assert_eq!(decode_tpdo1(&t1), Some((0x1237, 0x8234_5678u32 as i32)));
        let t2 = CanFrame::new(0x283, &[0xFF, 0xFF, 0xFF, 0xFF, 0x10, 0x00]).unwrap();
        assert_eq!(decode_tpdo2(&t2), Some((-1, 16)));
        let short = CanFrame::new(0x183, &[0x37, 0x12]).unwrap();
        assert_eq!(decode_tpdo1(&short), None);
    }

    #[test]
    fn four_drives_fit_at_500_hz_but_not_at_1_khz_with_full_feedback() {
        let full = cycle_load(4, Feedback::Full);
        // 55 + 4 × (95 + 115 + 115)
        assert_eq!(full.bits_per_cycle(), 55 + 4 * 325);
        assert_eq!(full.verdict(1000.0, 1e6), Verdict::Refuse);
        assert_eq!(full.verdict(500.0, 1e6), Verdict::Warn); // 67.75 %
        let minimal = cycle_load(4, Feedback::Minimal);
        assert_eq!(minimal.bits_per_cycle(), 55 + 4 * 210);
        assert!((minimal.fraction(1000.0, 1e6) - 0.895).abs() < 1e-12);
        // Two buses of two drives each at 1 kHz, full feedback.
        let half = cycle_load(2, Feedback::Full);
        assert!((half.fraction(1000.0, 1e6) - 0.705).abs() < 1e-12);
        assert_eq!(
            cycle_load(1, Feedback::Minimal).verdict(250.0, 1e6),
            Verdict::Ok
        );
    }
}
