//! The framed Control stream (format: [`crate::wire::frames`]) on the server's Unix sockets, for
//! a client on the same host: one session per connection (or one batch of them), served by a
//! thread of its own with blocking reads and writes, so a message costs one `read` and one
//! `write` and no runtime wake-up (over gRPC it crosses h2's connection task, tonic's codec and
//! the runtime's epoll on each side: issue 17).
//!
//! The messages and their answers are the Control stream's ([`Held::control`] answers both) or,
//! after a batch open, the ControlBatch stream's ([`HeldBatch::answer`] answers both), so the
//! same samples give the same torques to the bit. Access is the socket's (file permissions,
//! [`super::listener::bind_unix`]), plus the server's tokens when it has any (`FrameOpen.token`).
//! A connection's first byte says which protocol it speaks ([`sniff`]): gRPC and frames share
//! the socket.
//!
//! A thread per connection is the price of the blocking loop; it is bounded by the server's
//! session limit (each framed connection holds at least one session), and a connection that does
//! not open within the attach timeout is closed.

use std::borrow::Cow;
use std::os::unix::io::AsRawFd;
use std::os::unix::net::UnixStream;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use prost::Message;
use tonic::Status;

use super::auth::{Principal, Tokens};
use super::batch_stream::HeldBatch;
use super::registry::Registry;
use super::stream::{stopping_status, Answer, Held};
use crate::telemetry::Metrics;
use crate::wire::frames::{
    push_frame, write_frames, FrameError, FrameReader, Kind, MAX_BODY_BYTES,
};
use crate::wire::proto::v1 as pb;
use crate::wire::stream_messages::{BatchResponseOut, HotRequest, Pooled};

/// How often an idle framed stream looks whether the server is stopping (a blocked read cannot
/// be woken otherwise; a busy one looks at every message).
const STOP_POLL: Duration = Duration::from_millis(200);

/// What the framed streams share with the gRPC service.
pub struct Frames {
    registry: Arc<Registry>,
    metrics: Arc<Metrics>,
    tokens: Option<Arc<Tokens>>,
    stopping: tokio::sync::watch::Receiver<bool>,
    attach_timeout: Duration,
    max_connections: usize,
    /// Connections being served (a thread each).
    active: Arc<AtomicUsize>,
}

impl Frames {
    pub(super) fn new(
        registry: Arc<Registry>,
        metrics: Arc<Metrics>,
        tokens: Option<Arc<Tokens>>,
        stopping: tokio::sync::watch::Receiver<bool>,
    ) -> Self {
        let limits = registry.limits();
        Self {
            attach_timeout: limits.attach_timeout,
            max_connections: limits.max_sessions,
            registry,
            metrics,
            tokens,
            stopping,
            active: Arc::new(AtomicUsize::new(0)),
        }
    }

    /// Framed connections still being served.
    pub fn active(&self) -> usize {
        self.active.load(Ordering::Acquire)
    }

    /// Serves one framed connection on a thread of its own (or refuses it when as many are
    /// served as the server hosts sessions).
    pub fn serve(self: &Arc<Self>, sock: UnixStream, accepted: Instant) {
        let conn = match Conn::new(sock) {
            Ok(c) => c,
            Err(e) => {
                tracing::debug!(error = %e, "a framed connection could not be set up");
                return;
            }
        };
        if self.active.fetch_add(1, Ordering::AcqRel) >= self.max_connections {
            self.active.fetch_sub(1, Ordering::AcqRel);
            conn.end(
                &self.metrics,
                Status::resource_exhausted(format!(
                    "the server serves at most {} framed connections (server.max_sessions)",
                    self.max_connections
                )),
                "",
            );
            return;
        }
        let slot = Slot(self.active.clone());
        let me = self.clone();
        let spawned = std::thread::Builder::new()
            .name("torqued-frames".into())
            .spawn(move || {
                // Given back however the thread ends (a panic included).
                let _slot = slot;
                me.connection(conn, accepted);
            });
        if let Err(e) = spawned {
            tracing::warn!(error = %e, "no thread for a framed connection; closed");
        }
    }

    fn connection(&self, mut conn: Conn, accepted: Instant) {
        let ending = match self.open(&mut conn, accepted) {
            Ok(Opened::One(held)) => {
                tracing::info!(session = %held.info.id, "framed stream attached");
                self.run(&mut conn, *held)
            }
            Ok(Opened::Batch(batch)) => {
                tracing::info!(sessions = batch.len(), "framed batch attached");
                self.run_batch(&mut conn, batch)
            }
            Err(ending) => ending,
        };
        if let Ending::Refused(status, field) = ending {
            conn.end(&self.metrics, status, &field);
        }
    }

    /// The magic and the FrameOpen, within the attach timeout; the session's core (or, for a
    /// batch open, the sessions' cores), and the Attached (BatchAttached) reply sent.
    fn open(&self, conn: &mut Conn, accepted: Instant) -> Result<Opened, Ending> {
        let deadline = accepted + self.attach_timeout;
        self.within(conn, deadline, "magic", |r| r.read_magic())?;
        let open = self.within(conn, deadline, "open", |r| {
            Ok(match r.next(MAX_BODY_BYTES)? {
                (Kind::Open, body) => pb::FrameOpen::decode(body).map_err(|e| {
                    refused(
                        Status::invalid_argument(format!("frame.body: not a FrameOpen: {e}")),
                        "frame.body",
                    )
                }),
                (kind, _) => Err(refused(
                    Status::invalid_argument(format!(
                        "frame.kind: the first frame must be a FrameOpen (kind 1), not kind {}",
                        kind as u8
                    )),
                    "frame.kind",
                )),
            })
        })??;
        let caller = self
            .caller(&open.token)
            .map_err(|s| refused(s, "open.token"))?;
        let hold = |id: &str| -> Result<Held, Status> {
            let (core, info, closed) = self.registry.attach(id, &caller)?;
            Ok(Held::new(
                core,
                info,
                closed,
                self.registry.clone(),
                self.metrics.clone(),
            ))
        };
        let opened = match (open.session_id.is_empty(), open.session_ids.is_empty()) {
            (false, true) => {
                let held = hold(&open.session_id).map_err(|s| refused(s, "open.session_id"))?;
                push_frame(&mut conn.out, Kind::Response, &held.attached_response());
                Opened::One(Box::new(held))
            }
            (true, false) => {
                let batch = HeldBatch::hold_all(
                    &open.session_ids,
                    "open.session_ids",
                    self.metrics.clone(),
                    hold,
                )
                .map_err(|r| refused(r.status, r.field))?;
                push_frame(
                    &mut conn.out,
                    Kind::BatchResponse,
                    &batch.attached_response(),
                );
                Opened::Batch(batch)
            }
            _ => {
                return Err(refused(
                    Status::invalid_argument(
                        "open.session_id: name one session (session_id) or a batch \
                         (session_ids), not both or neither",
                    ),
                    "open.session_id",
                ))
            }
        };
        self.metrics.framed_streams.fetch_add(1, Ordering::Relaxed);
        conn.send().map_err(|_| Ending::Gone)?;
        Ok(opened)
    }

    /// `read` until it gives its result (a timeout loses nothing: it is called again), the
    /// server stops (UNAVAILABLE), or `deadline` passes (DEADLINE_EXCEEDED, `what` at fault).
    fn within<T>(
        &self,
        conn: &mut Conn,
        deadline: Instant,
        what: &'static str,
        mut read: impl FnMut(&mut FrameReader<UnixStream>) -> Result<T, FrameError>,
    ) -> Result<T, Ending> {
        loop {
            if *self.stopping.borrow() {
                return Err(refused(stopping_status(), ""));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(refused(
                    Status::deadline_exceeded(format!(
                        "attach: no FrameOpen within {} s of connecting",
                        self.attach_timeout.as_secs_f64()
                    )),
                    what,
                ));
            }
            conn.set_timeout(left.min(STOP_POLL).max(Duration::from_millis(1)));
            match read(&mut conn.reader) {
                Ok(v) => return Ok(v),
                Err(e) if e.is_timeout() => continue,
                Err(e) => return Err(refusal(e)),
            }
        }
    }

    fn caller(&self, token: &str) -> Result<Principal, Status> {
        match &self.tokens {
            None => Ok(Principal::anonymous()),
            Some(_) if token.is_empty() => Err(Status::unauthenticated(
                "open.token: missing; this server takes bearer tokens",
            )),
            Some(tokens) => tokens
                .principal(token)
                .ok_or_else(|| Status::unauthenticated("open.token: unknown token")),
        }
    }

    /// Answers every ControlRequest until the client leaves (the session is kept for a
    /// re-attach: [`Held`]'s drop) or the stream must end with a status. The loop the Control
    /// stream runs, with a read and a write for transport: no allocation once the buffers have
    /// grown.
    fn run(&self, conn: &mut Conn, mut held: Held) -> Ending {
        conn.set_timeout(STOP_POLL);
        loop {
            let msg = match self.next_request::<pb::ControlRequest>(
                conn,
                Kind::Request,
                "a client sends ControlRequests (kind 2) after its FrameOpen",
            ) {
                Ok(m) => m,
                Err(ending) => return ending,
            };
            if held.is_closed() {
                return refused(Status::not_found("the session was closed"), "");
            }
            let received = Instant::now();
            match held.control(&msg.0, received) {
                Answer::Nothing => continue,
                Answer::One(reply) => push_frame(&mut conn.out, Kind::Response, &reply),
                Answer::Two(reply, then) => {
                    push_frame(&mut conn.out, Kind::Response, &reply);
                    push_frame(&mut conn.out, Kind::Response, &then);
                }
            }
            self.metrics.reply.observe(received.elapsed());
            if conn.send().is_err() {
                return Ending::Gone;
            }
        }
    }
}

impl Frames {
    /// Answers every BatchRequest until the client leaves (the sessions are kept for a
    /// re-attach) or the stream must end with a status: the ControlBatch stream's loop
    /// ([`HeldBatch::answer`]), with a read and a write for transport.
    fn run_batch(&self, conn: &mut Conn, mut batch: HeldBatch) -> Ending {
        conn.set_timeout(STOP_POLL);
        loop {
            let msg = match self.next_request::<pb::BatchRequest>(
                conn,
                Kind::BatchRequest,
                "after a batch open a client sends BatchRequests (kind 5)",
            ) {
                Ok(m) => m,
                Err(ending) => return ending,
            };
            if let Some(status) = batch.closed() {
                return refused(status, "");
            }
            let received = Instant::now();
            let Some(replies) = batch.answer(&msg.0) else {
                continue;
            };
            push_frame(
                &mut conn.out,
                Kind::BatchResponse,
                &BatchResponseOut::Replies(replies),
            );
            self.metrics.reply.observe(received.elapsed());
            if conn.send().is_err() {
                return Ending::Gone;
            }
        }
    }
}

impl Frames {
    /// The next request of a framed stream's loop, a frame of `kind` decoded through the pool,
    /// read again after each timeout until the server stops. `Err` is the ending: the server
    /// stopping (UNAVAILABLE), a frame of another kind (`expected` says what the stream takes),
    /// a body that does not decode, or a read that failed.
    fn next_request<M: HotRequest>(
        &self,
        conn: &mut Conn,
        kind: Kind,
        expected: &str,
    ) -> Result<Pooled<M>, Ending> {
        loop {
            if *self.stopping.borrow() {
                return Err(refused(stopping_status(), ""));
            }
            return match conn.reader.next(MAX_BODY_BYTES) {
                Ok((k, body)) if k == kind => Pooled::<M>::decode(body).map_err(|e| {
                    refused(
                        Status::invalid_argument(format!("frame.body: not a {}: {e}", M::NAME)),
                        "frame.body",
                    )
                }),
                Ok((k, _)) => Err(refused(
                    Status::invalid_argument(format!(
                        "frame.kind: {expected}, not kind {}",
                        k as u8
                    )),
                    "frame.kind",
                )),
                Err(e) if e.is_timeout() => continue,
                Err(e) => Err(refusal(e)),
            };
        }
    }
}

/// What a FrameOpen attached.
enum Opened {
    /// Boxed: a session's held core is large beside a batch's list (once per open).
    One(Box<Held>),
    Batch(HeldBatch),
}

/// One of the `active` connections, given back when dropped.
struct Slot(Arc<AtomicUsize>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// How a framed stream ends.
enum Ending {
    /// With a FrameStatus telling why, and the part at fault ("" for none).
    Refused(Status, Cow<'static, str>),
    /// The client left or the connection failed: nobody to tell.
    Gone,
}

/// Ends with a FrameStatus: `status`, and `field` the part at fault ("" for none).
fn refused(status: Status, field: impl Into<Cow<'static, str>>) -> Ending {
    Ending::Refused(status, field.into())
}

/// How a stream that could not be read ends.
fn refusal(e: FrameError) -> Ending {
    match e {
        FrameError::Closed | FrameError::Truncated | FrameError::Io(_) => Ending::Gone,
        FrameError::BadMagic => refused(Status::invalid_argument(e.to_string()), "magic"),
        FrameError::UnknownKind(_) => {
            refused(Status::invalid_argument(e.to_string()), "frame.kind")
        }
        FrameError::TooLong { .. } => {
            refused(Status::resource_exhausted(e.to_string()), "frame.length")
        }
    }
}

/// One framed connection: its socket read through a [`FrameReader`], written directly, with
/// one reply buffer reused.
struct Conn {
    reader: FrameReader<UnixStream>,
    writer: UnixStream,
    out: Vec<u8>,
}

impl Conn {
    fn new(sock: UnixStream) -> std::io::Result<Self> {
        sock.set_nonblocking(false)?;
        // A client that stops reading fills the socket; a write that cannot finish within this
        // ends the connection rather than pinning the thread past the server's stop.
        sock.set_write_timeout(Some(STOP_POLL))?;
        let writer = sock.try_clone()?;
        Ok(Self {
            reader: FrameReader::new(sock),
            writer,
            out: Vec::with_capacity(1024),
        })
    }

    fn set_timeout(&self, t: Duration) {
        // Only fails for a zero duration, which no caller passes.
        let _ = self.reader.get_ref().set_read_timeout(Some(t));
    }

    fn send(&mut self) -> std::io::Result<()> {
        write_frames(&mut self.writer, &mut self.out)
    }

    /// Ends the stream with `status` (a FrameStatus frame, then the connection is closed),
    /// counted with the server's other errors.
    fn end(mut self, metrics: &Metrics, status: Status, field: &str) {
        metrics.count_error(status.code());
        tracing::debug!(code = ?status.code(), reason = status.message(), "framed stream ended");
        let frame = pb::FrameStatus {
            code: status.code() as i32,
            message: status.message().to_string(),
            field: field.to_string(),
        };
        push_frame(&mut self.out, Kind::Status, &frame);
        let _ = self.send();
        let _ = self.writer.shutdown(std::net::Shutdown::Write);
    }
}

/// What a new Unix connection speaks.
pub enum Sniffed {
    /// Its first byte is the framed stream's magic's; when it was accepted.
    Frames(UnixStream, Instant),
    /// Anything else: gRPC (HTTP/2's preface starts "PRI").
    Grpc(UnixStream),
    /// It closed, failed, or sent nothing within `within`.
    Gone,
}

/// Waits for a new connection's first byte, without taking it, and tells which protocol the
/// client speaks. Both send first and at once, so a connection that sends nothing within
/// `within` is dropped.
pub async fn sniff(sock: UnixStream, within: Duration) -> Sniffed {
    let accepted = Instant::now();
    let Ok(s) = tokio::net::UnixStream::from_std(sock) else {
        return Sniffed::Gone;
    };
    let first = tokio::time::timeout(within, async {
        loop {
            if s.readable().await.is_err() {
                return None;
            }
            match s.try_io(tokio::io::Interest::READABLE, || peek_byte(&s)) {
                Ok(b) => return b,
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => continue,
                Err(_) => return None,
            }
        }
    })
    .await;
    let Ok(Some(byte)) = first else {
        return Sniffed::Gone;
    };
    match s.into_std() {
        Ok(std) if byte == crate::wire::frames::MAGIC[0] => Sniffed::Frames(std, accepted),
        Ok(std) => Sniffed::Grpc(std),
        Err(_) => Sniffed::Gone,
    }
}

/// The next byte on the socket, left there (`MSG_PEEK`); `None` at end of stream.
fn peek_byte(s: &impl AsRawFd) -> std::io::Result<Option<u8>> {
    let mut b = 0u8;
    // SAFETY: recv writes at most 1 byte into `b`, which lives through the call; the descriptor
    // is the caller's open socket.
    let n = unsafe {
        libc::recv(
            s.as_raw_fd(),
            (&mut b as *mut u8).cast(),
            1,
            libc::MSG_PEEK | libc::MSG_DONTWAIT,
        )
    };
    match n {
        0 => Ok(None),
        1 => Ok(Some(b)),
        _ => Err(std::io::Error::last_os_error()),
    }
}
