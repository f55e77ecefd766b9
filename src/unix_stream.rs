//! A Unix stream socket that the runtime's epoll watches for reading only: writes go straight to
//! the socket, and only a write that finds its buffer full waits (on a second descriptor of the
//! same socket, registered for writing just while it waits).
//!
//! Why: tokio registers a socket for reading *and* writing, edge-triggered. On a Unix stream
//! socket the kernel signals "writable" every time the peer reads (`unix_write_space`, unlike
//! TCP, which signals only after a full buffer has drained), so each message the peer takes
//! wakes this side's thread once more for nothing: `strace -f` of a server serving one Control
//! stream over a Unix socket shows, per sample, `recvfrom`, `writev`, then an `epoll_wait` that
//! returns `EPOLLOUT` alone as soon as the client has read the reply, before the one that brings
//! the next sample; the client's side shows the same. A 1 kHz loop does not fill a socket
//! buffer, so registered for reading only the stream is woken once per message.

use std::io::{self, IoSlice, Read, Write};
use std::os::unix::net::UnixStream as StdUnixStream;
use std::pin::Pin;
use std::task::{ready, Context, Poll};

use tokio::io::unix::AsyncFd;
use tokio::io::{AsyncRead, AsyncWrite, Interest, ReadBuf};

/// A connected Unix stream socket, woken by the runtime for reading only (see the module docs).
pub struct UnixStream {
    socket: AsyncFd<StdUnixStream>,
    /// A second descriptor of the socket, registered for writing while a write waits for room.
    write_waiter: Option<AsyncFd<StdUnixStream>>,
}

impl UnixStream {
    /// Takes a connected socket (made non-blocking here) onto the current runtime.
    pub fn from_std(socket: StdUnixStream) -> io::Result<Self> {
        socket.set_nonblocking(true)?;
        Ok(Self {
            socket: register(socket, Interest::READABLE)?,
            write_waiter: None,
        })
    }

    /// Writes with `write` until it goes through; on a full buffer waits for room on the write
    /// waiter, made for the occasion and dropped (deregistered) once a write succeeds again.
    fn poll_write_with(
        &mut self,
        cx: &mut Context<'_>,
        mut write: impl FnMut(&StdUnixStream) -> io::Result<usize>,
    ) -> Poll<io::Result<usize>> {
        loop {
            match write(self.socket.get_ref()) {
                Ok(n) => {
                    self.write_waiter = None;
                    return Poll::Ready(Ok(n));
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => {}
                Err(e) => return Poll::Ready(Err(e)),
            }
            let waiter = match self.write_waiter {
                Some(ref w) => w,
                // Registering reports the socket writable at once if room appeared meanwhile.
                None => &*self.write_waiter.insert(register(
                    self.socket.get_ref().try_clone()?,
                    Interest::WRITABLE,
                )?),
            };
            let mut guard = ready!(waiter.poll_write_ready(cx))?;
            guard.clear_ready();
        }
    }
}

/// Registers `socket` with the current runtime's reactor for `interest` (panics outside a
/// runtime, as every tokio socket constructor does).
fn register(socket: StdUnixStream, interest: Interest) -> io::Result<AsyncFd<StdUnixStream>> {
    // SAFETY: a std `UnixStream` owns its descriptor: it stays open, and `as_raw_fd` returns it,
    // for as long as the stream lives, which is inside the `AsyncFd` from here on.
    Ok(unsafe { AsyncFd::register_with_interest(socket, interest) }?)
}

impl AsyncRead for UnixStream {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        loop {
            let mut guard = ready!(this.socket.poll_read_ready(cx))?;
            let unfilled = buf.initialize_unfilled();
            let len = unfilled.len();
            match guard.try_io(|s| s.get_ref().read(unfilled)) {
                Ok(Ok(n)) => {
                    // A short read drained the socket: the next read would find nothing, so
                    // wait for the next edge instead of trying (tokio's sockets do the same).
                    if n > 0 && n < len {
                        guard.clear_ready();
                    }
                    buf.advance(n);
                    return Poll::Ready(Ok(()));
                }
                Ok(Err(e)) => return Poll::Ready(Err(e)),
                // Would block: the readiness was cleared; wait for the next edge.
                Err(_) => continue,
            }
        }
    }
}

impl AsyncWrite for UnixStream {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        self.get_mut().poll_write_with(cx, |mut s| s.write(buf))
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        self.get_mut()
            .poll_write_with(cx, |mut s| s.write_vectored(bufs))
    }

    fn is_write_vectored(&self) -> bool {
        true
    }

    fn poll_flush(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<io::Result<()>> {
        // Nothing is buffered here.
        Poll::Ready(Ok(()))
    }

    fn poll_shutdown(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<io::Result<()>> {
        Poll::Ready(self.socket.get_ref().shutdown(std::net::Shutdown::Write))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tokio::io::{AsyncReadExt, AsyncWriteExt};

    /// More than a socket buffer holds, both ways at once: the writes that find the buffer full
    /// wait on the write waiter and every byte arrives in order.
    #[tokio::test]
    async fn a_full_buffer_waits_for_room_and_loses_nothing() {
        let (a, b) = StdUnixStream::pair().unwrap();
        let (mut a, mut b) = (
            UnixStream::from_std(a).unwrap(),
            UnixStream::from_std(b).unwrap(),
        );
        let data: Vec<u8> = (0..4_000_000u32).map(|i| (i % 251) as u8).collect();
        let sent = data.clone();
        let writer = tokio::spawn(async move {
            a.write_all(&sent).await.unwrap();
            a.shutdown().await.unwrap();
            a
        });
        let mut got = Vec::new();
        b.read_to_end(&mut got).await.unwrap();
        assert_eq!(got.len(), data.len());
        assert!(got == data, "the bytes arrive in order");
        let a = writer.await.unwrap();
        assert!(
            a.write_waiter.is_none(),
            "the waiter is dropped once a write succeeds"
        );
    }

    #[tokio::test]
    async fn the_peer_closing_ends_the_reads() {
        let (a, b) = StdUnixStream::pair().unwrap();
        let mut b = UnixStream::from_std(b).unwrap();
        (&a).write_all(b"ping").unwrap();
        drop(a);
        let mut got = Vec::new();
        b.read_to_end(&mut got).await.unwrap();
        assert_eq!(got, b"ping");
        // Writing to a closed peer is an error, not a hang.
        let e = b.write_all(&[0u8; 1 << 20]).await.unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::BrokenPipe);
    }
}
