//! CAN bus load of the cyclic exchange, worst case: every frame with its maximum bit stuffing.
//!
//! A classic standard frame with n data bytes takes at most C(n) = 8n + 47 + ⌊(34 + 8n − 1)/4⌋
//! bits: 47 fixed bits (SOF, id, control, CRC, delimiters, ACK, EOF, intermission) and one stuff
//! bit per four of the 34 + 8n stuffable bits after the first. A [`CycleLoad`] is the list of
//! frames one cycle puts on the bus; which frames those are depends on the drive and its PDO
//! layout (the EPOS4's CST exchange: `epos4::cst::cycle_load`).
//!
//! ```
//! use torqued_canopen::canopen::busload::{frame_bits, CycleLoad};
//! assert_eq!((frame_bits(0), frame_bits(4), frame_bits(8)), (55, 95, 135));
//! let load = CycleLoad::from_frames([("SYNC".to_string(), 0), ("RPDO1".to_string(), 4)]);
//! assert_eq!(load.bits_per_cycle(), 55 + 95);
//! assert!((load.fraction(1000.0, 1_000_000.0) - 0.15).abs() < 1e-12);
//! ```

/// Worst-case bits of a standard (11-bit id) data frame with `data_bytes` bytes.
pub fn frame_bits(data_bytes: usize) -> usize {
    let n = data_bytes.min(8);
    8 * n + 47 + (34 + 8 * n - 1) / 4
}

/// The frames of one cycle, each with its data length.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleLoad {
    /// (what, data bytes) per frame.
    pub frames: Vec<(String, usize)>,
}

/// Whether the agent may run at this load.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Ok,
    /// Above 60 %: runs, with a warning (little room for SDOs, EMCYs and retransmissions).
    Warn,
    /// Above 80 %: refused unless forced.
    Refuse,
}

impl CycleLoad {
    /// A cycle of these frames: (what, data bytes) each.
    pub fn from_frames(frames: impl IntoIterator<Item = (String, usize)>) -> Self {
        Self {
            frames: frames.into_iter().collect(),
        }
    }

    pub fn bits_per_cycle(&self) -> usize {
        self.frames.iter().map(|(_, n)| frame_bits(*n)).sum()
    }

    /// The bus's busy fraction at `rate_hz` cycles per second on a `bitrate` bit/s bus.
    pub fn fraction(&self, rate_hz: f64, bitrate: f64) -> f64 {
        self.bits_per_cycle() as f64 * rate_hz / bitrate
    }

    pub fn verdict(&self, rate_hz: f64, bitrate: f64) -> Verdict {
        let f = self.fraction(rate_hz, bitrate);
        if f > 0.8 {
            Verdict::Refuse
        } else if f > 0.6 {
            Verdict::Warn
        } else {
            Verdict::Ok
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_bits_follow_the_worst_case_formula() {
        // Worked by hand: 4 bytes → 32 + 47 + ⌊65/4⌋ = 95.
        let expect = [55, 65, 75, 85, 95, 105, 115, 125, 135];
        for (n, e) in expect.iter().enumerate() {
            assert_eq!(frame_bits(n), *e, "{n} bytes");
        }
    }
}
