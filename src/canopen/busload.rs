//! CAN bus load of the cyclic exchange, worst case: every frame with its maximum bit stuffing.
//!
//! A classic standard frame with n data bytes takes at most C(n) = 8n + 47 + ⌊(34 + 8n − 1)/4⌋
//! bits: 47 fixed bits (SOF, id, control, CRC, delimiters, ACK, EOF, intermission) and one stuff
//! bit per four of the 34 + 8n stuffable bits after the first. Per cycle the master sends SYNC and
//! one RPDO per drive, and each drive answers with its TPDOs.
//!
//! ```
//! use torqued::canopen::busload::{frame_bits, CycleLoad, Feedback};
//! assert_eq!((frame_bits(0), frame_bits(4), frame_bits(8)), (55, 95, 135));
//! let load = CycleLoad::new(4, Feedback::Full);
//! assert_eq!(load.bits_per_cycle(), 1355);
//! assert!((load.fraction(1000.0, 1_000_000.0) - 1.355).abs() < 1e-12); // 4 drives at 1 kHz do not fit
//! ```

/// Worst-case bits of a standard (11-bit id) data frame with `data_bytes` bytes.
pub fn frame_bits(data_bytes: usize) -> usize {
    let n = data_bytes.min(8);
    8 * n + 47 + (34 + 8 * n - 1) / 4
}

/// What each drive reports every cycle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Feedback {
    /// Statusword + position (one 6-byte TPDO); velocity is estimated by the server.
    Minimal,
    /// Statusword + position, then velocity + torque (two 6-byte TPDOs).
    Full,
}

/// The frames of one cycle: SYNC, then per drive one 4-byte RPDO (controlword + target torque)
/// and its TPDOs.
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
    pub fn new(drives: usize, feedback: Feedback) -> Self {
        let mut frames = vec![("SYNC".to_string(), 0)];
        for d in 1..=drives {
            frames.push((format!("drive {d} RPDO1 (controlword + target torque)"), 4));
            frames.push((format!("drive {d} TPDO1 (statusword + position)"), 6));
            if feedback == Feedback::Full {
                frames.push((format!("drive {d} TPDO2 (velocity + torque)"), 6));
            }
        }
        Self { frames }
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

    #[test]
    fn four_drives_fit_at_500_hz_but_not_at_1_khz_with_full_feedback() {
        let full = CycleLoad::new(4, Feedback::Full);
        // 55 + 4 × (95 + 115 + 115)
        assert_eq!(full.bits_per_cycle(), 55 + 4 * 325);
        assert_eq!(full.verdict(1000.0, 1e6), Verdict::Refuse);
        assert_eq!(full.verdict(500.0, 1e6), Verdict::Warn); // 67.75 %
        let minimal = CycleLoad::new(4, Feedback::Minimal);
        assert_eq!(minimal.bits_per_cycle(), 55 + 4 * 210);
        assert!((minimal.fraction(1000.0, 1e6) - 0.895).abs() < 1e-12);
        // Two buses of two drives each at 1 kHz, full feedback.
        let half = CycleLoad::new(2, Feedback::Full);
        assert!((half.fraction(1000.0, 1e6) - 0.705).abs() < 1e-12);
        assert_eq!(
            CycleLoad::new(1, Feedback::Minimal).verdict(250.0, 1e6),
            Verdict::Ok
        );
    }
}
