//! The SDO client (CiA 301): expedited and segmented upload (read) and download (write), one
//! transfer at a time per server, with a timeout on an injected clock and abort codes decoded to
//! their names. The caller sends the frames this returns and feeds back the server's answers.
//!
//! ```
//! use std::time::Duration;
//! use torqued_canopen::canopen::{CanFrame, NodeId, sdo::{SdoClient, Progress}};
//! let mut c = SdoClient::new(NodeId::new(1).unwrap(), Duration::from_millis(100));
//! let t0 = Duration::ZERO;
//! let req = c.upload(0x6041, 0, t0).unwrap();
//! assert_eq!((req.id(), req.data()), (0x601, &[0x40, 0x41, 0x60, 0, 0, 0, 0, 0][..]));
//! // The drive answers expedited, 2 bytes: statusword 0x0237.
//! let ans = CanFrame::new(0x581, &[0x4B, 0x41, 0x60, 0, 0x37, 0x02, 0, 0]).unwrap();
//! assert_eq!(c.on_response(&ans, t0).unwrap(), Some(Progress::Uploaded(vec![0x37, 0x02])));
//! ```

use std::time::Duration;

use super::{cob, CanFrame, NodeId};

/// The name of an SDO abort code.
pub fn abort_name(code: u32) -> &'static str {
    match code {
        0x0503_0000 => "toggle bit not alternated",
        0x0504_0000 => "SDO protocol timed out",
        0x0504_0001 => "client/server command specifier not valid or unknown",
        0x0504_0005 => "out of memory",
        0x0601_0000 => "unsupported access to an object",
        0x0601_0001 => "attempt to read a write-only object",
        0x0601_0002 => "attempt to write a read-only object",
        0x0602_0000 => "object does not exist in the object dictionary",
        0x0604_0041 => "object cannot be mapped to the PDO",
        0x0604_0042 => "the objects to be mapped would exceed the PDO length",
        0x0604_0043 => "general parameter incompatibility",
        0x0604_0047 => "general internal incompatibility in the device",
        0x0606_0000 => "access failed due to a hardware error",
        0x0607_0010 => "data type does not match, length of service parameter does not match",
        0x0607_0012 => "data type does not match, length of service parameter too high",
        0x0607_0013 => "data type does not match, length of service parameter too low",
        0x0609_0011 => "sub-index does not exist",
        0x0609_0030 => "invalid value for parameter",
        0x0609_0031 => "value of parameter written too high",
        0x0609_0032 => "value of parameter written too low",
        0x0609_0036 => "maximum value is less than minimum value",
        0x0800_0000 => "general error",
        0x0800_0020 => "data cannot be transferred or stored to the application",
        0x0800_0021 => "data cannot be transferred or stored because of local control",
        0x0800_0022 => "data cannot be transferred or stored because of the present device state",
        0x0800_0023 => "no object dictionary present",
        _ => "unknown abort code",
    }
}

/// One SDO write of a configuration sequence (PDO mapping, drive setup).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SdoWrite {
    pub index: u16,
    pub sub: u8,
    /// Little-endian, as many bytes as the object's type.
    pub data: Vec<u8>,
}

impl SdoWrite {
    pub fn u8(index: u16, sub: u8, v: u8) -> Self {
        Self {
            index,
            sub,
            data: vec![v],
        }
    }
    pub fn u16(index: u16, sub: u8, v: u16) -> Self {
        Self {
            index,
            sub,
            data: v.to_le_bytes().to_vec(),
        }
    }
    pub fn i8(index: u16, sub: u8, v: i8) -> Self {
        Self::u8(index, sub, v as u8)
    }
    pub fn i16(index: u16, sub: u8, v: i16) -> Self {
        Self::u16(index, sub, v as u16)
    }
    pub fn u32(index: u16, sub: u8, v: u32) -> Self {
        Self {
            index,
            sub,
            data: v.to_le_bytes().to_vec(),
        }
    }
}

/// A transfer that failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    #[error("{node}: SDO {index:#06x}.{sub} aborted by the drive: {name} ({code:#010x})")]
    Aborted {
        node: NodeId,
        index: u16,
        sub: u8,
        code: u32,
        name: &'static str,
    },
    #[error("{node}: SDO {index:#06x}.{sub}: no answer within {timeout:?}")]
    Timeout {
        node: NodeId,
        index: u16,
        sub: u8,
        timeout: Duration,
    },
    /// The server broke the protocol; `abort` is the frame to send it.
    #[error("{node}: SDO {index:#06x}.{sub}: {reason}")]
    Protocol {
        node: NodeId,
        index: u16,
        sub: u8,
        reason: String,
        abort: CanFrame,
    },
    #[error("{node}: an SDO transfer is already running")]
    Busy { node: NodeId },
}

/// What a response led to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Progress {
    /// Send this frame next (a segment request or a segment).
    Send(CanFrame),
    /// The read finished with these bytes.
    Uploaded(Vec<u8>),
    /// The write finished.
    Downloaded,
}

#[derive(Debug, Clone, PartialEq, Eq)]
enum Transfer {
    Idle,
    /// Waiting for the initiate answer.
    UploadInit,
    UploadSegments {
        toggle: bool,
        size: Option<usize>,
        data: Vec<u8>,
    },
    DownloadInit {
        expedited: bool,
        data: Vec<u8>,
    },
    DownloadSegments {
        toggle: bool,
        offset: usize,
        data: Vec<u8>,
        /// The length of the segment in flight.
        sent: usize,
    },
}

/// An SDO client for one server (drive).
#[derive(Debug, Clone)]
pub struct SdoClient {
    node: NodeId,
    timeout: Duration,
    transfer: Transfer,
    index: u16,
    sub: u8,
    /// When the last request was sent.
    since: Duration,
}

fn frame(node: NodeId, data: [u8; 8]) -> CanFrame {
    CanFrame::build(cob::SDO_RX + u16::from(node.get()), &data)
}

/// The abort frame for a transfer, in either direction's layout.
pub fn abort_frame(cob_id: u16, index: u16, sub: u8, code: u32) -> CanFrame {
    let i = index.to_le_bytes();
    let c = code.to_le_bytes();
    CanFrame::build(cob_id, &[0x80, i[0], i[1], sub, c[0], c[1], c[2], c[3]])
}

impl SdoClient {
    pub fn new(node: NodeId, timeout: Duration) -> Self {
        Self {
            node,
            timeout,
            transfer: Transfer::Idle,
            index: 0,
            sub: 0,
            since: Duration::ZERO,
        }
    }

    pub fn node(&self) -> NodeId {
        self.node
    }

    pub fn is_idle(&self) -> bool {
        self.transfer == Transfer::Idle
    }

    fn begin(&mut self, index: u16, sub: u8, now: Duration) -> Result<[u8; 8], SdoError> {
        if !self.is_idle() {
            return Err(SdoError::Busy { node: self.node });
        }
        self.index = index;
        self.sub = sub;
        self.since = now;
        let i = index.to_le_bytes();
        Ok([0, i[0], i[1], sub, 0, 0, 0, 0])
    }

    /// Starts reading `index.sub`; returns the request to send.
    pub fn upload(&mut self, index: u16, sub: u8, now: Duration) -> Result<CanFrame, SdoError> {
        let mut d = self.begin(index, sub, now)?;
        d[0] = 0x40;
        self.transfer = Transfer::UploadInit;
        Ok(frame(self.node, d))
    }

    /// Starts writing `data` to `index.sub` (expedited up to 4 bytes, segmented beyond).
    pub fn download(
        &mut self,
        index: u16,
        sub: u8,
        data: &[u8],
        now: Duration,
    ) -> Result<CanFrame, SdoError> {
        let mut d = self.begin(index, sub, now)?;
        let expedited = data.len() <= 4;
        if expedited {
            // ccs = 1, e = 1, s = 1, n = unused bytes.
            d[0] = 0x23 | (((4 - data.len()) as u8) << 2);
            d[4..4 + data.len()].copy_from_slice(data);
        } else {
            d[0] = 0x21;
            d[4..8].copy_from_slice(&(data.len() as u32).to_le_bytes());
        }
        self.transfer = Transfer::DownloadInit {
            expedited,
            data: data.to_vec(),
        };
        Ok(frame(self.node, d))
    }

    /// Fails the running transfer if its server has been silent for longer than the timeout; the
    /// caller should then send [`abort_frame`] with code 0x05040000.
    pub fn poll(&mut self, now: Duration) -> Result<(), SdoError> {
        if !self.is_idle() && now.saturating_sub(self.since) > self.timeout {
            self.transfer = Transfer::Idle;
            return Err(SdoError::Timeout {
                node: self.node,
                index: self.index,
                sub: self.sub,
                timeout: self.timeout,
            });
        }
        Ok(())
    }

    fn protocol(&mut self, reason: impl Into<String>, code: u32) -> SdoError {
        self.transfer = Transfer::Idle;
        SdoError::Protocol {
            node: self.node,
            index: self.index,
            sub: self.sub,
            reason: reason.into(),
            abort: abort_frame(
                cob::SDO_RX + u16::from(self.node.get()),
                self.index,
                self.sub,
                code,
            ),
        }
    }

    fn multiplexer_matches(&self, d: &[u8]) -> bool {
        u16::from_le_bytes([d[1], d[2]]) == self.index && d[3] == self.sub
    }

    /// Feeds a frame from the bus. Frames not from this client's server, and frames while idle,
    /// are ignored (`Ok(None)`).
    pub fn on_response(
        &mut self,
        f: &CanFrame,
        now: Duration,
    ) -> Result<Option<Progress>, SdoError> {
        if f.id() != cob::SDO_TX + u16::from(self.node.get()) || self.is_idle() {
            return Ok(None);
        }
        let d = f.data();
        if d.len() != 8 {
            return Err(self.protocol(format!("an SDO answer of {} bytes", d.len()), 0x0504_0001));
        }
        self.since = now;
        let scs = d[0] >> 5;
        if d[0] == 0x80 {
            let code = u32::from_le_bytes([d[4], d[5], d[6], d[7]]);
            self.transfer = Transfer::Idle;
            return Err(SdoError::Aborted {
                node: self.node,
                index: self.index,
                sub: self.sub,
                code,
                name: abort_name(code),
            });
        }
        match std::mem::replace(&mut self.transfer, Transfer::Idle) {
            Transfer::Idle => Ok(None),
            Transfer::UploadInit => {
                if scs != 2 || !self.multiplexer_matches(d) {
                    return Err(self.protocol("not an answer to the upload request", 0x0504_0001));
                }
                let (e, s, n) = (
                    d[0] & 0x02 != 0,
                    d[0] & 0x01 != 0,
                    usize::from((d[0] >> 2) & 0x03),
                );
                if e {
                    let len = if s { 4 - n } else { 4 };
                    return Ok(Some(Progress::Uploaded(d[4..4 + len].to_vec())));
                }
                let size = s.then(|| u32::from_le_bytes([d[4], d[5], d[6], d[7]]) as usize);
                self.transfer = Transfer::UploadSegments {
                    toggle: false,
                    size,
                    data: Vec::with_capacity(size.unwrap_or(0).min(4096)),
                };
                Ok(Some(Progress::Send(self.segment_request(false))))
            }
            Transfer::UploadSegments {
                toggle,
                size,
                mut data,
            } => {
                if scs != 0 {
                    return Err(self.protocol("not an upload segment", 0x0504_0001));
                }
                if (d[0] & 0x10 != 0) != toggle {
                    return Err(self.protocol("toggle bit not alternated", 0x0503_0000));
                }
                let unused = usize::from((d[0] >> 1) & 0x07);
                data.extend_from_slice(&d[1..8 - unused]);
                if d[0] & 0x01 != 0 {
                    if let Some(size) = size {
                        if data.len() != size {
                            return Err(self.protocol(
                                format!("announced {size} bytes, sent {}", data.len()),
                                0x0607_0010,
                            ));
                        }
                    }
                    return Ok(Some(Progress::Uploaded(data)));
                }
                if data.len() > (1 << 20) {
                    return Err(self.protocol("more than 1 MiB", 0x0504_0005));
                }
                self.transfer = Transfer::UploadSegments {
                    toggle: !toggle,
                    size,
                    data,
                };
                Ok(Some(Progress::Send(self.segment_request(!toggle))))
            }
            Transfer::DownloadInit { expedited, data } => {
                if scs != 3 || !self.multiplexer_matches(d) {
                    return Err(self.protocol("not an answer to the download request", 0x0504_0001));
                }
                if expedited {
                    return Ok(Some(Progress::Downloaded));
                }
                let (seg, sent) = self.download_segment(&data, 0, false);
                self.transfer = Transfer::DownloadSegments {
                    toggle: false,
                    offset: 0,
                    data,
                    sent,
                };
                Ok(Some(Progress::Send(seg)))
            }
            Transfer::DownloadSegments {
                toggle,
                offset,
                data,
                sent,
            } => {
                if scs != 1 {
                    return Err(self.protocol("not a download segment answer", 0x0504_0001));
                }
                if (d[0] & 0x10 != 0) != toggle {
                    return Err(self.protocol("toggle bit not alternated", 0x0503_0000));
                }
                let offset = offset + sent;
                if offset >= data.len() {
                    return Ok(Some(Progress::Downloaded));
                }
                let (seg, sent) = self.download_segment(&data, offset, !toggle);
                self.transfer = Transfer::DownloadSegments {
                    toggle: !toggle,
                    offset,
                    data,
                    sent,
                };
                Ok(Some(Progress::Send(seg)))
            }
        }
    }

    fn segment_request(&self, toggle: bool) -> CanFrame {
        frame(
            self.node,
            [0x60 | (u8::from(toggle) << 4), 0, 0, 0, 0, 0, 0, 0],
        )
    }

    /// The segment of `data` from `offset` (up to 7 bytes) and its length.
    fn download_segment(&self, data: &[u8], offset: usize, toggle: bool) -> (CanFrame, usize) {
        let len = (data.len() - offset).min(7);
        let last = offset + len == data.len();
        let mut d = [0u8; 8];
        d[0] = (u8::from(toggle) << 4) | (((7 - len) as u8) << 1) | u8::from(last);
        d[1..1 + len].copy_from_slice(&data[offset..offset + len]);
        (frame(self.node, d), len)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn node() -> NodeId {
        NodeId::new(4).unwrap()
    }

    fn answer(d: [u8; 8]) -> CanFrame {
        CanFrame::new(0x584, &d).unwrap()
    }

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn expedited_download_of_each_length() {
        for (len, cmd) in [(1usize, 0x2Fu8), (2, 0x2B), (3, 0x27), (4, 0x23)] {
            let mut c = SdoClient::new(node(), 100 * MS);
            let data = [0x11, 0x22, 0x33, 0x44];
            let req = c.download(0x1017, 0, &data[..len], Duration::ZERO).unwrap();
            assert_eq!(req.id(), 0x604);
            assert_eq!(req.data()[..4], [cmd, 0x17, 0x10, 0x00]);
            assert_eq!(&req.data()[4..4 + len], &data[..len]);
            let ok = c.on_response(&answer([0x60, 0x17, 0x10, 0, 0, 0, 0, 0]), MS);
            assert_eq!(ok.unwrap(), Some(Progress::Downloaded));
            assert!(c.is_idle());
        }
    }

    #[test]
    fn expedited_upload_with_and_without_size() {
        let mut c = SdoClient::new(node(), 100 * MS);
        c.upload(0x1018, 1, Duration::ZERO).unwrap();
        let r = c.on_response(&answer([0x43, 0x18, 0x10, 1, 0xFB, 0, 0, 0]), MS);
        assert_eq!(r.unwrap(), Some(Progress::Uploaded(vec![0xFB, 0, 0, 0])));
        c.upload(0x1018, 1, Duration::ZERO).unwrap();
        let r = c.on_response(&answer([0x42, 0x18, 0x10, 1, 1, 2, 3, 4]), MS);
        assert_eq!(
            r.unwrap(),
            Some(Progress::Uploaded(vec![1, 2, 3, 4])),
            "size not given"
        );
    }

    /// A server side for the segmented tests, written from the standard, not from the client.
    fn serve_upload_segments(c: &mut SdoClient, payload: &[u8]) -> Vec<u8> {
        let size = (payload.len() as u32).to_le_bytes();
        let mut next = c
            .on_response(
                &answer([0x41, 0x08, 0x10, 0, size[0], size[1], size[2], size[3]]),
                MS,
            )
            .unwrap();
        let mut offset = 0;
        let mut toggle = 0u8;
        loop {
            match next {
                Some(Progress::Send(req)) => {
                    assert_eq!(req.data()[0], 0x60 | (toggle << 4), "segment request");
                    let len = (payload.len() - offset).min(7);
                    let last = offset + len == payload.len();
                    let mut d = [0u8; 8];
                    d[0] = (toggle << 4) | (((7 - len) as u8) << 1) | u8::from(last);
                    d[1..1 + len].copy_from_slice(&payload[offset..offset + len]);
                    offset += len;
                    toggle ^= 1;
                    next = c.on_response(&answer(d), MS).unwrap();
                }
                Some(Progress::Uploaded(data)) => return data,
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn segmented_upload_of_a_string() {
        for payload in [&b"EPOS4 50/5"[..], b"1234567", b"12345678901234", b"x"] {
            let mut c = SdoClient::new(node(), 100 * MS);
            c.upload(0x1008, 0, Duration::ZERO).unwrap();
            assert_eq!(serve_upload_segments(&mut c, payload), payload);
            assert!(c.is_idle());
        }
    }

    #[test]
    fn segmented_download_sends_seven_byte_segments_with_alternating_toggles() {
        let payload: Vec<u8> = (0..17).collect();
        let mut c = SdoClient::new(node(), 100 * MS);
        let init = c.download(0x2000, 1, &payload, Duration::ZERO).unwrap();
        assert_eq!(init.data(), &[0x21, 0x00, 0x20, 1, 17, 0, 0, 0]);
        let mut next = c
            .on_response(&answer([0x60, 0, 0x20, 1, 0, 0, 0, 0]), MS)
            .unwrap();
        let mut got = Vec::new();
        let mut toggle = 0u8;
        loop {
            match next {
                Some(Progress::Send(seg)) => {
                    let d = seg.data();
                    assert_eq!(d[0] >> 5, 0, "ccs = 0");
                    assert_eq!((d[0] >> 4) & 1, toggle);
                    let unused = usize::from((d[0] >> 1) & 7);
                    got.extend_from_slice(&d[1..8 - unused]);
                    let last = d[0] & 1 == 1;
                    assert_eq!(last, got.len() == payload.len());
                    next = c
                        .on_response(&answer([0x20 | (toggle << 4), 0, 0, 0, 0, 0, 0, 0]), MS)
                        .unwrap();
                    toggle ^= 1;
                }
                Some(Progress::Downloaded) => break,
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(got, payload);
    }

    #[test]
    fn aborts_are_named_and_end_the_transfer() {
        let mut c = SdoClient::new(node(), 100 * MS);
        c.download(0x6071, 0, &[0, 0], Duration::ZERO).unwrap();
        let e = c
            .on_response(&answer([0x80, 0x71, 0x60, 0, 0x00, 0x00, 0x02, 0x06]), MS)
            .unwrap_err();
        assert_eq!(
            e,
            SdoError::Aborted {
                node: node(),
                index: 0x6071,
                sub: 0,
                code: 0x0602_0000,
                name: "object does not exist in the object dictionary"
            }
        );
        assert!(c.is_idle());
        assert!(
            e.to_string().contains("node 4: SDO 0x6071.0 aborted"),
            "{e}"
        );
    }

    #[test]
    fn a_wrong_toggle_or_multiplexer_aborts_with_the_right_code() {
        let mut c = SdoClient::new(node(), 100 * MS);
        c.upload(0x1008, 0, Duration::ZERO).unwrap();
        c.on_response(&answer([0x41, 0x08, 0x10, 0, 20, 0, 0, 0]), MS)
            .unwrap();
        let e = c
            .on_response(&answer([0x10, 1, 2, 3, 4, 5, 6, 7]), MS)
            .unwrap_err();
        let SdoError::Protocol { abort, .. } = e else {
            panic!("{e:?}");
        };
        assert_eq!(abort.id(), 0x604);
        assert_eq!(abort.data(), &[0x80, 0x08, 0x10, 0, 0x00, 0x00, 0x03, 0x05]);
        let mut c = SdoClient::new(node(), 100 * MS);
        c.upload(0x1008, 0, Duration::ZERO).unwrap();
        let e = c
            .on_response(&answer([0x4B, 0x09, 0x10, 0, 0, 0, 0, 0]), MS)
            .unwrap_err();
        assert!(
            matches!(e, SdoError::Protocol { .. }),
            "answer for another object"
        );
    }

    #[test]
    fn silence_times_out_and_one_transfer_at_a_time() {
        let mut c = SdoClient::new(node(), 100 * MS);
        c.upload(0x6041, 0, Duration::ZERO).unwrap();
        assert_eq!(
            c.upload(0x6041, 0, Duration::ZERO).unwrap_err(),
            SdoError::Busy { node: node() }
        );
        assert!(c.poll(100 * MS).is_ok());
        assert!(matches!(c.poll(101 * MS), Err(SdoError::Timeout { .. })));
        assert!(c.is_idle());
        // Other nodes' answers and answers while idle are not ours.
        let other = CanFrame::new(0x585, &[0x60, 0, 0, 0, 0, 0, 0, 0]).unwrap();
        assert_eq!(c.on_response(&other, MS).unwrap(), None);
        assert_eq!(c.on_response(&answer([0x60; 8]), MS).unwrap(), None);
    }
}
