//! The framed Control stream's client ([`crate::wire::frames`]): one session driven over the
//! server's Unix socket with blocking reads and writes, for a client on the server's host. The
//! session is created over gRPC as usual ([`super::Client::create_session`]); only its stream
//! is framed. The answers are a Control stream's, to the bit.
//!
//! ```no_run
//! use torqued::client::frames::FramedStream;
//! use torqued::client::Reply;
//!
//! fn drive(session_id: &str) -> Result<(), torqued::client::frames::FramedError> {
//!     let path = std::path::Path::new("/run/torqued/torqued.sock");
//!     let mut stream = FramedStream::open(path, None, session_id, None)?;
//!     if let Reply::Torque(t) = stream.step(0, 0.0, &[0.0; 4], &[0.0; 4])? {
//!         println!("{:?} N·m", t.tau_nm);
//!     }
//!     Ok(())
//! }
//! ```

use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use prost::Message;

use super::Reply;
use crate::wire::frames::{
    push_frame, write_frames, FrameBuffer, FrameError, FrameReader, Kind, Taken, MAGIC,
    MAX_BODY_BYTES,
};
use crate::wire::proto::v1 as pb;

/// Why a framed stream could not be opened or went on no further.
#[derive(Debug, thiserror::Error)]
pub enum FramedError {
    #[error("connecting to unix:{}: {source}", path.display())]
    Connect {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The server ended the stream with a FrameStatus (the session, if attached, is kept).
    #[error("the server ended the stream: {code:?}: {message}{}",
        if field.is_empty() { String::new() } else { format!(" (field {field})") })]
    Ended {
        code: tonic::Code,
        message: String,
        field: String,
    },
    #[error(transparent)]
    Frame(#[from] FrameError),
    #[error("the server sent {0}")]
    Protocol(String),
}

impl From<std::io::Error> for FramedError {
    fn from(e: std::io::Error) -> Self {
        FramedError::Frame(FrameError::Io(e))
    }
}

/// An attached framed Control stream.
pub struct FramedStream {
    reader: FrameReader<UnixStream>,
    writer: UnixStream,
    out: Vec<u8>,
    /// The state message, reused sample after sample (its vectors keep their capacity).
    state: pb::ControlRequest,
    /// The session as it was at the attach.
    pub session: pb::Session,
}

impl FramedStream {
    /// Connects to the server's Unix socket at `path` and attaches `session_id` (`token`: the
    /// bearer token, when the server takes tokens). `timeout` bounds every later read (`None`:
    /// wait for ever).
    pub fn open(
        path: &Path,
        token: Option<&str>,
        session_id: &str,
        timeout: Option<Duration>,
    ) -> Result<Self, FramedError> {
        let sock = UnixStream::connect(path).map_err(|source| FramedError::Connect {
            path: path.to_path_buf(),
            source,
        })?;
        sock.set_read_timeout(timeout)?;
        let writer = sock.try_clone()?;
        let mut s = Self {
            reader: FrameReader::new(sock),
            writer,
            out: opening(token, session_id),
            state: empty_state(),
            session: pb::Session::default(),
        };
        write_frames(&mut s.writer, &mut s.out)?;
        s.session = attached(s.message()?)?;
        Ok(s)
    }

    /// Sends any client message.
    pub fn send(&mut self, msg: &pb::ControlRequest) -> Result<(), FramedError> {
        push_frame(&mut self.out, Kind::Request, msg);
        Ok(write_frames(&mut self.writer, &mut self.out)?)
    }

    /// Sends one state sample (empty `qd_rad_s` when the server estimates velocities), without
    /// allocating once the first has been sent.
    pub fn send_state(
        &mut self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
    ) -> Result<(), FramedError> {
        set_state(&mut self.state, seq, t_s, q_rad, qd_rad_s, false);
        push_frame(&mut self.out, Kind::Request, &self.state);
        Ok(write_frames(&mut self.writer, &mut self.out)?)
    }

    /// The next server message; [`FramedError::Ended`] when the server ended the stream,
    /// `Frame(Closed)` when the connection closed without a word.
    pub fn message(&mut self) -> Result<pb::control_response::Msg, FramedError> {
        let (kind, body) = self.reader.next(MAX_BODY_BYTES)?;
        server_message(kind, body)
    }

    /// Sends a sample and waits for its answer, skipping events that are not about it (as
    /// [`super::ControlStream::step`]) and a torque for an earlier sample (one a timed-out
    /// `step` left behind).
    pub fn step(
        &mut self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
    ) -> Result<Reply, FramedError> {
        self.send_state(seq, t_s, q_rad, qd_rad_s)?;
        loop {
            match self.message()? {
                pb::control_response::Msg::Torque(t) if t.seq == seq => {
                    return Ok(Reply::Torque(t))
                }
                pb::control_response::Msg::Event(e)
                    if e.kind == pb::EventKind::SampleRejected as i32 && e.seq == seq =>
                {
                    return Ok(Reply::Rejected(e))
                }
                _ => continue,
            }
        }
    }
}

/// The bytes a client opens with: the magic and its FrameOpen.
fn opening(token: Option<&str>, session_id: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(&MAGIC);
    let open = pb::FrameOpen {
        token: token.unwrap_or_default().to_string(),
        session_id: session_id.to_string(),
    };
    push_frame(&mut out, Kind::Open, &open);
    out
}

/// The session an open was answered with, or why not.
fn attached(first: pb::control_response::Msg) -> Result<pb::Session, FramedError> {
    match first {
        pb::control_response::Msg::Attached(a) => Ok(a.session.unwrap_or_default()),
        other => Err(FramedError::Protocol(format!(
            "{other:?} where an Attached was due"
        ))),
    }
}

fn empty_state() -> pb::ControlRequest {
    pb::ControlRequest {
        msg: Some(pb::control_request::Msg::State(pb::StateSample::default())),
    }
}

/// Overwrites the reused state message (its vectors keep their capacity).
fn set_state(
    req: &mut pb::ControlRequest,
    seq: u64,
    t_s: f64,
    q_rad: &[f64],
    qd_rad_s: &[f64],
    restart: bool,
) {
    if let Some(pb::control_request::Msg::State(s)) = &mut req.msg {
        s.seq = seq;
        s.t_s = t_s;
        s.q_rad.clear();
        s.q_rad.extend_from_slice(q_rad);
        s.qd_rad_s.clear();
        s.qd_rad_s.extend_from_slice(qd_rad_s);
        s.restart = restart;
    }
}

/// A server frame read as what it says: a reply, or the status that ended the stream.
fn server_message(kind: Kind, body: &[u8]) -> Result<pb::control_response::Msg, FramedError> {
    match kind {
        Kind::Response => pb::ControlResponse::decode(body)
            .map_err(|e| FramedError::Protocol(format!("an unreadable ControlResponse: {e}")))?
            .msg
            .ok_or_else(|| FramedError::Protocol("an empty ControlResponse".into())),
        Kind::Status => {
            let s = pb::FrameStatus::decode(body)
                .map_err(|e| FramedError::Protocol(format!("an unreadable FrameStatus: {e}")))?;
            Err(FramedError::Ended {
                code: tonic::Code::from_i32(s.code),
                message: s.message,
                field: s.field,
            })
        }
        Kind::Open | Kind::Request => Err(FramedError::Protocol(format!(
            "a client's frame (kind {})",
            kind as u8
        ))),
    }
}

/// A framed stream opened from async code (the edge agent's link), in two halves a `select!`
/// can use apart: the reader's [`AsyncFramedReader::message`] is cancel-safe (dropped before it
/// returns, it loses nothing; the next call goes on from there); the writer's sends are not
/// (dropped part-way, a frame is half written): await them to the end, in a `select!` branch's
/// body rather than as one of its futures.
pub async fn open_async(
    path: &Path,
    token: Option<&str>,
    session_id: &str,
) -> Result<(AsyncFramedWriter, AsyncFramedReader, pb::Session), FramedError> {
    let sock = tokio::net::UnixStream::connect(path)
        .await
        .map_err(|source| FramedError::Connect {
            path: path.to_path_buf(),
            source,
        })?;
    let (read, write) = sock.into_split();
    let mut writer = AsyncFramedWriter {
        half: write,
        out: opening(token, session_id),
        state: empty_state(),
    };
    writer.flush().await?;
    let mut reader = AsyncFramedReader {
        half: read,
        buf: FrameBuffer::default(),
    };
    let session = attached(reader.message().await?)?;
    Ok((writer, reader, session))
}

/// The sending half of an async framed stream.
pub struct AsyncFramedWriter {
    half: tokio::net::unix::OwnedWriteHalf,
    out: Vec<u8>,
    state: pb::ControlRequest,
}

impl AsyncFramedWriter {
    /// Writes what is buffered (and empties the buffer, whatever happens).
    async fn flush(&mut self) -> Result<(), FramedError> {
        let mut at = 0;
        let result = loop {
            if at == self.out.len() {
                break Ok(());
            }
            if let Err(e) = self.half.writable().await {
                break Err(e);
            }
            match self.half.try_write(&self.out[at..]) {
                Ok(n) => at += n,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(e) => break Err(e),
            }
        };
        self.out.clear();
        Ok(result?)
    }

    /// Sends any client message.
    pub async fn send(&mut self, msg: &pb::ControlRequest) -> Result<(), FramedError> {
        push_frame(&mut self.out, Kind::Request, msg);
        self.flush().await
    }

    /// Sends one state sample, `restart` marking the first of an arm, without allocating once
    /// the first has been sent.
    pub async fn send_sample(
        &mut self,
        seq: u64,
        t_s: f64,
        q_rad: &[f64],
        qd_rad_s: &[f64],
        restart: bool,
    ) -> Result<(), FramedError> {
        set_state(&mut self.state, seq, t_s, q_rad, qd_rad_s, restart);
        push_frame(&mut self.out, Kind::Request, &self.state);
        self.flush().await
    }
}

/// The receiving half of an async framed stream.
pub struct AsyncFramedReader {
    half: tokio::net::unix::OwnedReadHalf,
    buf: FrameBuffer,
}

impl AsyncFramedReader {
    /// The next server message ([`FramedStream::message`]'s errors). Cancel-safe.
    pub async fn message(&mut self) -> Result<pb::control_response::Msg, FramedError> {
        loop {
            match self.buf.take(MAX_BODY_BYTES)? {
                Taken::Frame(kind, at) => return server_message(kind, self.buf.body(at)),
                Taken::More => {
                    let wanted = self.buf.wanted();
                    self.half.readable().await?;
                    match self.half.try_read(self.buf.room(wanted)) {
                        Ok(0) => return Err(self.buf.closed().into()),
                        Ok(n) => self.buf.filled(n),
                        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                        Err(e) => return Err(e.into()),
                    }
                }
            }
        }
    }
}
