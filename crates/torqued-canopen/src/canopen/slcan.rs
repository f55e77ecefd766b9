//! slcan (Lawicel ASCII): the line protocol of USB-CAN adapters such as the CANable, and of the
//! user-space bus hub the tests will use (this machine has no SocketCAN). Pure: bytes in, items
//! out.
//!
//! Lines end in `\r`. A standard frame is `tIIIL` + 2·L hex digits (`t201` `4` `0F00D204`); `T`
//! is an extended frame (8 id digits), `r`/`R` remote frames; a bare `\r` acknowledges a command
//! and BEL (0x07) refuses one. `S0`…`S8` set the bit rate, `O` opens the channel, `C` closes it.
//!
//! ```
//! use torqued_canopen::canopen::{CanFrame, slcan};
//! let f = CanFrame::new(0x201, &[0x0F, 0x00, 0xD2, 0x04]).unwrap();
//! let mut line = String::new();
//! slcan::encode(&f, &mut line);
//! assert_eq!(line, "t20140F00D204\r");
//! let mut d = slcan::Decoder::default();
//! let items: Vec<_> = d.feed(line.as_bytes()).collect();
//! assert_eq!(items, vec![Ok(slcan::Item::Frame(f))]);
//! ```

use std::fmt::Write as _;

use super::CanFrame;

/// Appends the slcan line of `f` (with its `\r`) to `out`.
pub fn encode(f: &CanFrame, out: &mut String) {
    let _ = write!(out, "t{:03X}{}", f.id(), f.data().len());
    for b in f.data() {
        let _ = write!(out, "{b:02X}");
    }
    out.push('\r');
}

/// The `Sn` command for a bit rate.
pub fn bitrate_command(bits_per_s: u32) -> Option<&'static str> {
    Some(match bits_per_s {
        10_000 => "S0\r",
        20_000 => "S1\r",
        50_000 => "S2\r",
        100_000 => "S3\r",
        125_000 => "S4\r",
        250_000 => "S5\r",
        500_000 => "S6\r",
        800_000 => "S7\r",
        1_000_000 => "S8\r",
        _ => return None,
    })
}

/// What one line was.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Item {
    Frame(CanFrame),
    /// A bare `\r` (or `z`/`Z`, a transmit acknowledgement some firmwares send).
    Ack,
    /// BEL: the adapter refused the last command.
    Refused,
    /// A frame CANopen does not use (extended id or remote request), kept raw.
    Ignored(String),
    /// A command line (`S8`, `O`, `C`, …), for a hub or a simulated adapter to answer.
    Command(String),
}

/// A line that is not slcan.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("slcan line {line:?}: {reason}")]
pub struct SlcanError {
    pub line: String,
    pub reason: &'static str,
}

/// Splits a byte stream into lines and decodes them. Lines longer than 64 bytes are refused
/// (the longest valid one, an extended frame with 8 bytes, has 26).
#[derive(Debug, Default, Clone)]
pub struct Decoder {
    buf: Vec<u8>,
    overlong: bool,
}

const MAX_LINE: usize = 64;

fn hex(b: &[u8]) -> Option<u32> {
    let s = std::str::from_utf8(b).ok()?;
    if s.is_empty() || !s.bytes().all(|c| c.is_ascii_hexdigit()) {
        return None;
    }
    u32::from_str_radix(s, 16).ok()
}

/// Decodes one line without its `\r`.
pub fn decode_line(line: &[u8]) -> Result<Item, SlcanError> {
    let err = |reason| SlcanError {
        line: String::from_utf8_lossy(line).into_owned(),
        reason,
    };
    match line.first() {
        None => Ok(Item::Ack),
        Some(b'z' | b'Z') if line.len() == 1 => Ok(Item::Ack),
        Some(b't') => {
            if line.len() < 5 {
                return Err(err("too short for tIIIL"));
            }
            let id = hex(&line[1..4]).ok_or_else(|| err("the id is not 3 hex digits"))?;
            let len = match line[4] {
                c @ b'0'..=b'8' => usize::from(c - b'0'),
                _ => return Err(err("the length is not a digit 0-8")),
            };
            let data = &line[5..];
            if data.len() != 2 * len {
                return Err(err("the data does not have 2 hex digits per byte"));
            }
            let mut bytes = [0u8; 8];
            for (k, pair) in data.chunks(2).enumerate() {
                bytes[k] = hex(pair).ok_or_else(|| err("the data is not hex"))? as u8;
            }
            CanFrame::new(id as u16, &bytes[..len])
                .map(Item::Frame)
                .map_err(|_| err("the id is beyond 0x7FF"))
        }
        Some(b'T' | b'r' | b'R') => Ok(Item::Ignored(String::from_utf8_lossy(line).into_owned())),
        Some(c) if c.is_ascii_uppercase() || c.is_ascii_digit() => {
            Ok(Item::Command(String::from_utf8_lossy(line).into_owned()))
        }
        Some(_) => Err(err("unknown line type")),
    }
}

impl Decoder {
    /// Feeds bytes; yields one item per complete line (BEL counts as a line of its own).
    pub fn feed<'a>(
        &'a mut self,
        bytes: &'a [u8],
    ) -> impl Iterator<Item = Result<Item, SlcanError>> + 'a {
        let mut i = 0;
        std::iter::from_fn(move || {
            while i < bytes.len() {
                let b = bytes[i];
                i += 1;
                match b {
                    0x07 => {
                        self.buf.clear();
                        return Some(Ok(Item::Refused));
                    }
                    b'\r' | b'\n' => {
                        if b == b'\n' && self.buf.is_empty() {
                            // A "\r\n" ending: the \r already ended the line.
                            continue;
                        }
                        let line = std::mem::take(&mut self.buf);
                        if std::mem::take(&mut self.overlong) {
                            return Some(Err(SlcanError {
                                line: String::from_utf8_lossy(&line).into_owned(),
                                reason: "longer than 64 bytes",
                            }));
                        }
                        return Some(decode_line(&line));
                    }
                    _ if self.buf.len() >= MAX_LINE => self.overlong = true,
                    _ => self.buf.push(b),
                }
            }
            None
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn all(d: &mut Decoder, s: &str) -> Vec<Result<Item, SlcanError>> {
        d.feed(s.as_bytes()).collect()
    }

    #[test]
    fn frames_of_every_length_round_trip() {
        for len in 0..=8usize {
            let data: Vec<u8> = (0..len as u8).map(|b| b.wrapping_mul(37)).collect();
            let f = CanFrame::new(0x7FF - len as u16, &data).unwrap();
            let mut line = String::new();
            encode(&f, &mut line);
            assert_eq!(line.len(), 5 + 2 * len + 1);
            let mut d = Decoder::default();
            assert_eq!(all(&mut d, &line), vec![Ok(Item::Frame(f))]);
        }
    }

    #[test]
    fn lines_split_across_reads_and_mixed_items() {
        let mut d = Decoder::default();
        assert!(all(&mut d, "t70").is_empty());
        let got = all(&mut d, "1105\r\x07\rT123456781AA\rS8\r");
        assert_eq!(
            got,
            vec![
                Ok(Item::Frame(CanFrame::new(0x701, &[0x05]).unwrap())),
                Ok(Item::Refused),
                Ok(Item::Ack),
                Ok(Item::Ignored("T123456781AA".into())),
                Ok(Item::Command("S8".into())),
            ]
        );
    }

    #[test]
    fn malformed_lines_are_errors_that_say_why() {
        let cases = [
            ("t12\r", "too short for tIIIL"),
            ("tXYZ0\r", "the id is not 3 hex digits"),
            ("t1239\r", "the length is not a digit 0-8"),
            ("t1232AA\r", "the data does not have 2 hex digits per byte"),
            ("t1231GG\r", "the data is not hex"),
            ("x\r", "unknown line type"),
        ];
        for (line, reason) in cases {
            let mut d = Decoder::default();
            let got = all(&mut d, line);
            assert_eq!(got.len(), 1, "{line:?}");
            assert_eq!(got[0].as_ref().unwrap_err().reason, reason, "{line:?}");
        }
        let mut d = Decoder::default();
        let long = format!("t123{}\rt0010\r", "A".repeat(100));
        let got = all(&mut d, &long);
        assert_eq!(got[0].as_ref().unwrap_err().reason, "longer than 64 bytes");
        assert_eq!(
            got[1],
            Ok(Item::Frame(CanFrame::new(0x001, &[]).unwrap())),
            "recovers"
        );
    }

    #[test]
    fn bit_rates() {
        assert_eq!(bitrate_command(1_000_000), Some("S8\r"));
        assert_eq!(bitrate_command(500_000), Some("S6\r"));
        assert_eq!(bitrate_command(333_333), None);
    }
}
