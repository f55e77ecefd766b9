//! The framed Control stream's client ([`crate::wire::frames`]): one session ([`FramedStream`])
//! or a batch of them ([`FramedBatch`]) driven over the server's Unix socket with blocking reads
//! and writes, for a client on the server's host. The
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
        let (reader, writer) = connect(path, timeout)?;
        let mut s = Self {
            reader,
            writer,
            out: opening(token, session_id, &[]),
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

/// A blocking connection to the server's socket at `path`, in a reading and a writing half;
/// `timeout` bounds every read (`None`: wait for ever).
fn connect(
    path: &Path,
    timeout: Option<Duration>,
) -> Result<(FrameReader<UnixStream>, UnixStream), FramedError> {
    let sock = UnixStream::connect(path).map_err(|source| FramedError::Connect {
        path: path.to_path_buf(),
        source,
    })?;
    sock.set_read_timeout(timeout)?;
    let writer = sock.try_clone()?;
    Ok((FrameReader::new(sock), writer))
}

/// The bytes a client opens with: the magic and its FrameOpen (one session, or a batch).
fn opening(token: Option<&str>, session_id: &str, session_ids: &[String]) -> Vec<u8> {
    let mut out = Vec::with_capacity(256);
    out.extend_from_slice(&MAGIC);
    let open = pb::FrameOpen {
        token: token.unwrap_or_default().to_string(),
        session_id: session_id.to_string(),
        session_ids: session_ids.to_vec(),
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
    server_frame::<pb::ControlResponse>(kind, body, Kind::Response)?
        .msg
        .ok_or_else(|| FramedError::Protocol("an empty ControlResponse".into()))
}

/// A server frame of kind `want` read as its message `M`; a FrameStatus as the status that
/// ended the stream; anything else as a protocol error.
fn server_frame<M: Message + Default>(
    kind: Kind,
    body: &[u8],
    want: Kind,
) -> Result<M, FramedError> {
    if kind == want {
        return M::decode(body)
            .map_err(|e| FramedError::Protocol(format!("an unreadable {want:?} frame: {e}")));
    }
    match kind {
        Kind::Status => {
            let s = pb::FrameStatus::decode(body)
                .map_err(|e| FramedError::Protocol(format!("an unreadable FrameStatus: {e}")))?;
            Err(FramedError::Ended {
                code: tonic::Code::from_i32(s.code),
                message: s.message,
                field: s.field,
            })
        }
        _ => Err(FramedError::Protocol(format!(
            "a {kind:?} frame (kind {}) where a {want:?} was due",
            kind as u8
        ))),
    }
}

/// An attached framed batch: several sessions on one connection, each tick's samples in one
/// BatchRequest and their answers in one BatchResponse — a ControlBatch stream
/// ([`super::BatchStream`]) without HTTP/2, answered by the same server code, so to the bit.
/// The sessions are created over gRPC as usual.
pub struct FramedBatch {
    reader: FrameReader<UnixStream>,
    writer: UnixStream,
    out: Vec<u8>,
    /// The sessions as they were at the attach, in the open's order: `BatchSample.session`
    /// indexes this.
    pub sessions: Vec<pb::Session>,
}

impl FramedBatch {
    /// Connects to the server's Unix socket at `path` and attaches `session_ids` (1 to 64, all
    /// or none), as [`FramedStream::open`] does one.
    pub fn open(
        path: &Path,
        token: Option<&str>,
        session_ids: &[String],
        timeout: Option<Duration>,
    ) -> Result<Self, FramedError> {
        let (reader, writer) = connect(path, timeout)?;
        let mut b = Self {
            reader,
            writer,
            out: opening(token, "", session_ids),
            sessions: Vec::new(),
        };
        write_frames(&mut b.writer, &mut b.out)?;
        b.sessions = match b.message()? {
            pb::batch_response::Msg::Attached(a) => a.sessions,
            other => {
                return Err(FramedError::Protocol(format!(
                    "{other:?} where a BatchAttached was due"
                )))
            }
        };
        Ok(b)
    }

    /// Sends any client message (a reused one allocates nothing once the first has been sent).
    pub fn send(&mut self, msg: &pb::BatchRequest) -> Result<(), FramedError> {
        push_frame(&mut self.out, Kind::BatchRequest, msg);
        Ok(write_frames(&mut self.writer, &mut self.out)?)
    }

    /// The next server message ([`FramedStream::message`]'s errors).
    pub fn message(&mut self) -> Result<pb::batch_response::Msg, FramedError> {
        let (kind, body) = self.reader.next(MAX_BODY_BYTES)?;
        server_frame::<pb::BatchResponse>(kind, body, Kind::BatchResponse)?
            .msg
            .ok_or_else(|| FramedError::Protocol("an empty BatchResponse".into()))
    }

    /// Sends one tick's message and waits for its replies. For a `SampleBatch` a reply batch
    /// about other samples is skipped (one a timed-out `step` left behind, or a refused
    /// trajectory update's): the one returned answers a sample of this seq.
    pub fn step(&mut self, msg: &pb::BatchRequest) -> Result<pb::ReplyBatch, FramedError> {
        self.send(msg)?;
        let seq = match &msg.msg {
            Some(pb::batch_request::Msg::Samples(b)) => b
                .samples
                .first()
                .and_then(|s| s.state.as_ref())
                .map(|s| s.seq),
            _ => None,
        };
        loop {
            let pb::batch_response::Msg::Replies(r) = self.message()? else {
                continue;
            };
            if seq.is_none_or(|seq| r.replies.iter().any(|x| reply_seq(x) == Some(seq))) {
                return Ok(r);
            }
        }
    }
}

/// The sample a batch reply is about: a torque's seq, or a refused sample's.
fn reply_seq(r: &pb::BatchReply) -> Option<u64> {
    match &r.reply {
        Some(pb::batch_reply::Reply::Torque(t)) => Some(t.seq),
        Some(pb::batch_reply::Reply::Event(e))
            if e.kind == pb::EventKind::SampleRejected as i32 =>
        {
            Some(e.seq)
        }
        _ => None,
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
        out: opening(token, session_id, &[]),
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
