//! The framed Control stream's wire format: a Control stream without HTTP/2, for a client on the
//! server's host (the edge agent beside the arm, `torqued loadgen --unix`). The server takes it on
//! its Unix sockets next to gRPC (`crate::server::frames`), the client is
//! `crate::client::frames`; the format is written out for other languages in `docs/frames.md`.
//!
//! ```text
//! client → server   "TQFRAME1"  then frames
//! frame             u32 LE body length | u8 kind | body (protobuf)
//! kinds             1 FrameOpen, 2 ControlRequest (client → server)
//!                   3 ControlResponse, 4 FrameStatus (server → client; a status ends it)
//!                   5 BatchRequest (client), 6 BatchResponse (server): a batch open's stream
//! ```
//!
//! Why a second transport: one session's Control round trip over gRPC costs ≈ 2.5–4× the bare
//! socket's ping-pong on the same host, nearly all of it in the HTTP/2 and tonic code on both
//! sides (issue 17); the same messages in length-prefixed frames cost little more than the socket.
//! The messages are the Control stream's own, answered by the same code, so the two transports
//! give the same torques to the bit.

use std::io::{self, Read, Write};

/// What a framed client writes first: a gRPC client's first bytes are HTTP/2's preface ("PRI"),
/// so the first byte tells the two apart.
pub const MAGIC: [u8; 8] = *b"TQFRAME1";

/// Bytes before a frame's body: its length (u32 LE) and its kind.
pub const HEADER_BYTES: usize = 5;

/// The largest body either side sends or takes (the gRPC message limit).
pub const MAX_BODY_BYTES: usize = super::MAX_MESSAGE_BYTES;

/// A frame's kind byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Kind {
    /// `FrameOpen`: the token and the session (or, for a batch, the sessions) to attach
    /// (client, first frame).
    Open = 1,
    /// `ControlRequest` (client).
    Request = 2,
    /// `ControlResponse` (server).
    Response = 3,
    /// `FrameStatus` (server): why the stream ends; the server closes after it.
    Status = 4,
    /// `BatchRequest` (client, after a batch open): the ControlBatch stream's messages.
    BatchRequest = 5,
    /// `BatchResponse` (server, after a batch open).
    BatchResponse = 6,
}

impl Kind {
    pub fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            1 => Kind::Open,
            2 => Kind::Request,
            3 => Kind::Response,
            4 => Kind::Status,
            5 => Kind::BatchRequest,
            6 => Kind::BatchResponse,
            _ => return None,
        })
    }
}

/// Why a frame could not be read.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The peer closed the connection between frames.
    #[error("the connection was closed")]
    Closed,
    /// The peer closed the connection inside a frame.
    #[error("the connection was closed inside a frame")]
    Truncated,
    #[error("frame.length: {len} bytes, more than the {max} allowed")]
    TooLong { len: usize, max: usize },
    #[error(
        "frame.kind: {0} is no frame kind (1 open, 2 request, 3 response, 4 status, \
         5 batch request, 6 batch response)"
    )]
    UnknownKind(u8),
    #[error("magic: the stream does not start with \"TQFRAME1\"")]
    BadMagic,
    /// A read or write failed (a read timeout is one: [`FrameReader`] keeps what it had).
    #[error(transparent)]
    Io(#[from] io::Error),
}

impl FrameError {
    /// A read timeout (`SO_RCVTIMEO`): nothing is lost, the next read goes on from there.
    pub fn is_timeout(&self) -> bool {
        matches!(self, FrameError::Io(e)
            if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut))
    }
}

/// Received bytes not yet taken as frames: one buffer, reused (it grows to the largest frame
/// seen, then no read allocates). Both readers, blocking ([`FrameReader`]) and async
/// (`crate::client::frames`), read into it and take whole frames out of it; a read that fails
/// or is cancelled loses nothing.
pub struct FrameBuffer {
    buf: Vec<u8>,
    /// The unread bytes are `buf[start..end]`.
    start: usize,
    end: usize,
}

/// What a buffer starts at.
const INITIAL_BUFFER_BYTES: usize = 4096;

impl Default for FrameBuffer {
    fn default() -> Self {
        Self {
            buf: vec![0; INITIAL_BUFFER_BYTES],
            start: 0,
            end: 0,
        }
    }
}

/// What [`FrameBuffer::take`] found.
pub enum Taken {
    /// A whole frame: its kind, and where its body is ([`FrameBuffer::body`], valid until the
    /// next read).
    Frame(Kind, std::ops::Range<usize>),
    /// Read more first.
    More,
}

impl FrameBuffer {
    /// Whether nothing unread is buffered (a close here is between frames).
    pub fn is_empty(&self) -> bool {
        self.start == self.end
    }

    /// Free space to read into, room made for `n` unread bytes in all (moving the unread bytes
    /// to the front, growing if even that is short).
    pub fn room(&mut self, n: usize) -> &mut [u8] {
        // Afterwards the free space is never empty: fewer than `n` bytes are unread.
        if self.buf.len() - self.start < n {
            self.buf.copy_within(self.start..self.end, 0);
            self.end -= self.start;
            self.start = 0;
            if self.buf.len() < n {
                self.buf.resize(n.max(2 * self.buf.len()), 0);
            }
        }
        &mut self.buf[self.end..]
    }

    /// `n` bytes were read into [`Self::room`].
    pub fn filled(&mut self, n: usize) {
        self.end = (self.end + n).min(self.buf.len());
    }

    /// Takes the magic, once at least its 8 bytes are in (`Ok(false)`: read more).
    pub fn take_magic(&mut self) -> Result<bool, FrameError> {
        if self.end - self.start < MAGIC.len() {
            return Ok(false);
        }
        let ok = self.buf[self.start..self.start + MAGIC.len()] == MAGIC;
        self.start += MAGIC.len();
        if ok {
            Ok(true)
        } else {
            Err(FrameError::BadMagic)
        }
    }

    /// The next frame if it is all in; a bad header (unknown kind, a body over `max` bytes) is
    /// refused as soon as it is in, before the body is read.
    pub fn take(&mut self, max: usize) -> Result<Taken, FrameError> {
        let unread = &self.buf[self.start..self.end];
        if unread.len() < HEADER_BYTES {
            return Ok(Taken::More);
        }
        let len = u32::from_le_bytes([unread[0], unread[1], unread[2], unread[3]]) as usize;
        let kind = Kind::from_byte(unread[4]).ok_or(FrameError::UnknownKind(unread[4]))?;
        if len > max {
            return Err(FrameError::TooLong { len, max });
        }
        if unread.len() < HEADER_BYTES + len {
            return Ok(Taken::More);
        }
        let body = self.start + HEADER_BYTES;
        self.start = body + len;
        if self.start == self.end {
            (self.start, self.end) = (0, 0);
        }
        Ok(Taken::Frame(kind, body..body + len))
    }

    /// A taken frame's body.
    pub fn body(&self, at: std::ops::Range<usize>) -> &[u8] {
        &self.buf[at]
    }

    /// How many unread bytes the next frame needs in all (its header, then the whole frame).
    pub fn wanted(&self) -> usize {
        let unread = &self.buf[self.start..self.end];
        if unread.len() < HEADER_BYTES {
            return HEADER_BYTES;
        }
        HEADER_BYTES + u32::from_le_bytes([unread[0], unread[1], unread[2], unread[3]]) as usize
    }

    /// The end of stream seen while reading: `Closed` between frames, `Truncated` inside one.
    pub fn closed(&self) -> FrameError {
        if self.is_empty() {
            FrameError::Closed
        } else {
            FrameError::Truncated
        }
    }
}

/// Reads frames from a blocking socket through a [`FrameBuffer`]: as much as the socket has at
/// each read, so a frame usually costs one `read`. A read that fails (a timeout) loses nothing:
/// the bytes already read stay for the next call.
pub struct FrameReader<R> {
    inner: R,
    buf: FrameBuffer,
}

impl<R: Read> FrameReader<R> {
    pub fn new(inner: R) -> Self {
        Self {
            inner,
            buf: FrameBuffer::default(),
        }
    }

    pub fn get_ref(&self) -> &R {
        &self.inner
    }

    /// One read into the buffer, for at least `n` unread bytes in all.
    fn read_more(&mut self, n: usize) -> Result<(), FrameError> {
        let got = self.inner.read(self.buf.room(n))?;
        if got == 0 {
            return Err(self.buf.closed());
        }
        self.buf.filled(got);
        Ok(())
    }

    /// Reads the magic a framed client starts with.
    pub fn read_magic(&mut self) -> Result<(), FrameError> {
        while !self.buf.take_magic()? {
            self.read_more(MAGIC.len())?;
        }
        Ok(())
    }

    /// The next frame: its kind and its body (borrowed until the next read). A body longer than
    /// `max` bytes is refused before it is read.
    pub fn next(&mut self, max: usize) -> Result<(Kind, &[u8]), FrameError> {
        loop {
            match self.buf.take(max)? {
                Taken::Frame(kind, at) => return Ok((kind, self.buf.body(at))),
                Taken::More => {
                    let wanted = self.buf.wanted();
                    self.read_more(wanted)?;
                }
            }
        }
    }
}

/// Appends one frame of `kind` holding `msg` to `out` (a buffer the caller reuses: no
/// allocation once it has grown to its largest frame).
pub fn push_frame(out: &mut Vec<u8>, kind: Kind, msg: &impl prost::Message) {
    let at = out.len();
    out.extend_from_slice(&[0, 0, 0, 0, kind as u8]);
    msg.encode_raw(out);
    let len = (out.len() - at - HEADER_BYTES) as u32;
    out[at..at + 4].copy_from_slice(&len.to_le_bytes());
}

/// Writes `frames` (one or more, from [`push_frame`]) in one write and empties the buffer.
pub fn write_frames(w: &mut impl Write, frames: &mut Vec<u8>) -> io::Result<()> {
    let r = w.write_all(frames);
    frames.clear();
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::proto::v1 as pb;
    use prost::Message;

    /// A reader that hands out its bytes in pieces of the given sizes, with a timeout between
    /// pieces where `timeouts` says, as a socket with a read timeout does.
    struct Pieces {
        data: Vec<u8>,
        at: usize,
        sizes: Vec<usize>,
        timeouts: Vec<bool>,
        call: usize,
    }

    impl Read for Pieces {
        fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
            let call = self.call;
            self.call += 1;
            if self.timeouts.get(call).copied().unwrap_or(false) {
                return Err(io::Error::new(io::ErrorKind::WouldBlock, "timed out"));
            }
            let size = self.sizes.get(call).copied().unwrap_or(usize::MAX);
            let n = size.min(out.len()).min(self.data.len() - self.at);
            out[..n].copy_from_slice(&self.data[self.at..self.at + n]);
            self.at += n;
            Ok(n)
        }
    }

    fn state(seq: u64) -> pb::ControlRequest {
        pb::ControlRequest {
            msg: Some(pb::control_request::Msg::State(pb::StateSample {
                seq,
                t_s: seq as f64 * 1e-3,
                q_rad: vec![0.1 * seq as f64; 4],
                qd_rad_s: vec![-0.2; 4],
                restart: false,
            })),
        }
    }

    /// Frames written by `push_frame` read back whole however the bytes arrive: one byte at a
    /// time, with timeouts in the middle of a header and of a body (nothing lost), and in one
    /// read of everything; a body bigger than the buffer grows it.
    #[test]
    fn frames_read_back_whatever_pieces_the_socket_gives() {
        let mut bytes = MAGIC.to_vec();
        let big = pb::ControlRequest {
            msg: Some(pb::control_request::Msg::State(pb::StateSample {
                q_rad: vec![1.5; 1000],
                ..Default::default()
            })),
        };
        let msgs = [state(1), big, state(2), state(3)];
        for m in &msgs {
            push_frame(&mut bytes, Kind::Request, m);
        }
        let n = bytes.len();
        let schedules: Vec<(Vec<usize>, Vec<bool>)> = vec![
            (vec![1; n + 10], vec![]),
            (vec![3; n + 10], (0..3 * n).map(|i| i % 3 == 1).collect()),
            (vec![n], vec![]),
            (
                vec![9, 4, 700, 1, 8000],
                vec![false, true, false, true, true],
            ),
        ];
        for (sizes, timeouts) in schedules {
            let mut r = FrameReader::new(Pieces {
                data: bytes.clone(),
                at: 0,
                sizes,
                timeouts,
                call: 0,
            });
            let mut read_magic = r.read_magic();
            while read_magic.as_ref().is_err_and(FrameError::is_timeout) {
                read_magic = r.read_magic();
            }
            read_magic.unwrap();
            for m in &msgs {
                let got = loop {
                    match r.next(MAX_BODY_BYTES) {
                        Ok((kind, body)) => {
                            assert_eq!(kind, Kind::Request);
                            break pb::ControlRequest::decode(body).unwrap();
                        }
                        Err(e) if e.is_timeout() => continue,
                        Err(e) => panic!("{e}"),
                    }
                };
                assert_eq!(&got, m);
            }
            let end = loop {
                match r.next(MAX_BODY_BYTES) {
                    Err(e) if e.is_timeout() => continue,
                    other => break other.map(|(k, b)| (k, b.len())),
                }
            };
            assert!(matches!(end, Err(FrameError::Closed)), "{end:?}");
        }
    }

    /// Each way a stream can be wrong is told apart: bad magic, an unknown kind, a body over the
    /// limit (refused from its header, before it is read), a close inside a frame.
    #[test]
    fn bad_streams_are_refused_by_what_is_wrong() {
        let read = |bytes: Vec<u8>| {
            let mut r = FrameReader::new(io::Cursor::new(bytes));
            r.read_magic()?;
            r.next(64).map(|(k, b)| (k, b.len()))
        };
        assert!(matches!(
            read(b"PRI * HTTP/2.0".to_vec()),
            Err(FrameError::BadMagic)
        ));
        let mut unknown = MAGIC.to_vec();
        unknown.extend_from_slice(&[0, 0, 0, 0, 9]);
        assert!(matches!(read(unknown), Err(FrameError::UnknownKind(9))));
        let mut long = MAGIC.to_vec();
        long.extend_from_slice(&[65, 0, 0, 0, 2]);
        assert!(matches!(
            read(long),
            Err(FrameError::TooLong { len: 65, max: 64 })
        ));
        let mut cut = MAGIC.to_vec();
        cut.extend_from_slice(&[10, 0, 0, 0, 2, 1, 2]);
        assert!(matches!(read(cut), Err(FrameError::Truncated)));
        let mut empty_body = MAGIC.to_vec();
        empty_body.extend_from_slice(&[0, 0, 0, 0, 2]);
        assert!(matches!(read(empty_body), Ok((Kind::Request, 0))));
        assert!(matches!(read(MAGIC.to_vec()), Err(FrameError::Closed)));
    }

    /// Two frames pushed into one buffer go out in one write and the buffer is emptied (kept).
    #[test]
    fn frames_go_out_together_and_the_buffer_is_kept() {
        let mut out = Vec::new();
        push_frame(&mut out, Kind::Response, &state(7));
        push_frame(&mut out, Kind::Status, &pb::FrameStatus::default());
        let mut sink = Vec::new();
        let cap = out.capacity();
        write_frames(&mut sink, &mut out).unwrap();
        assert!(out.is_empty());
        assert_eq!(out.capacity(), cap);
        let body = state(7).encode_to_vec();
        assert_eq!(&sink[..4], &(body.len() as u32).to_le_bytes());
        assert_eq!(sink[4], Kind::Response as u8);
        assert_eq!(&sink[5..5 + body.len()], &body[..]);
        assert_eq!(&sink[5 + body.len()..], &[0, 0, 0, 0, Kind::Status as u8]);
    }
}
