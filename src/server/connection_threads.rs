//! The server's connections on threads of their own ([`crate::runtime_threads`]): each thread
//! runs its own copy of the gRPC server over the connections it is dealt. The listeners are read
//! on the main runtime, which deals each accepted connection to the next thread in turn; the
//! connection then stays there, its socket, HTTP/2 task and streams polled by that one thread.
//!
//! What runs there is only what a connection's calls do; the server's own tasks (the session
//! reaper, the experiment workers, the metrics endpoint, an agent's arm) stay on the main
//! runtime, so they outlive any connection and stop with the server. The price of a thread per
//! group of connections: a handler that computed for long would hold up every connection on its
//! thread. None does: store calls go to blocking tasks, runs and tuning to the experiment
//! workers, and a Control step takes microseconds.

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use futures_util::{Stream, StreamExt};
use tokio::sync::mpsc;

use super::frames::{self, Frames};
use super::listener::{Accepted, Conn};

/// The connections dealt to one thread, as the gRPC server there takes them. It ends when the
/// dispatcher stops (the server is shutting down), which starts that server's graceful stop.
pub struct Incoming(mpsc::UnboundedReceiver<Accepted>);

impl Stream for Incoming {
    type Item = io::Result<Conn>;
    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        self.0.poll_recv(cx).map(|c| c.map(Accepted::into_conn))
    }
}

/// Deals accepted connections to the threads' servers, round robin.
pub struct Dispatcher {
    threads: Vec<mpsc::UnboundedSender<Accepted>>,
    next: usize,
}

/// A dispatcher for `count` threads (at least one) and the incoming connections of each, in
/// the same order.
pub fn dispatcher(count: usize) -> (Dispatcher, Vec<Incoming>) {
    let (threads, incoming) = (0..count.max(1))
        .map(|_| {
            let (tx, rx) = mpsc::unbounded_channel();
            (tx, Incoming(rx))
        })
        .unzip();
    (Dispatcher { threads, next: 0 }, incoming)
}

impl Dispatcher {
    /// Deals every connection `incoming` yields until `stop` resolves (or the listeners end),
    /// then drops the listeners (new clients are refused at once) and the threads' queues, which
    /// starts each thread's graceful stop. An accept error (e.g. out of file descriptors) is
    /// logged and the next connection awaited, as tonic's own accept loop does.
    ///
    /// A Unix connection is first sniffed ([`frames::sniff`], in a task of its own so that a
    /// slow client holds up nobody): a framed client's goes to `frames`, a gRPC one is dealt.
    pub async fn run(
        mut self,
        incoming: impl Stream<Item = io::Result<Accepted>>,
        stop: impl Future<Output = ()>,
        frames: Arc<Frames>,
        sniff_within: Duration,
    ) {
        let mut incoming = std::pin::pin!(incoming);
        let mut stop = std::pin::pin!(stop);
        let (sniffed_tx, mut sniffed) = mpsc::unbounded_channel();
        loop {
            let conn = tokio::select! {
                _ = &mut stop => break,
                c = incoming.next() => c,
                Some(grpc) = sniffed.recv() => {
                    self.deal(Accepted::Unix(grpc));
                    continue;
                }
            };
            match conn {
                None => break,
                Some(Err(e)) => {
                    tracing::warn!(error = %e, "accepting a connection failed");
                    // Out of descriptors fails again at once: do not spin on it.
                    tokio::time::sleep(Duration::from_millis(10)).await;
                }
                Some(Ok(Accepted::Unix(s))) => {
                    let (frames, back) = (frames.clone(), sniffed_tx.clone());
                    tokio::spawn(async move {
                        match frames::sniff(s, sniff_within).await {
                            frames::Sniffed::Frames(s, accepted) => frames.serve(s, accepted),
                            frames::Sniffed::Grpc(s) => {
                                let _ = back.send(s);
                            }
                            frames::Sniffed::Gone => {}
                        }
                    });
                }
                Some(Ok(conn)) => self.deal(conn),
            }
        }
    }

    fn deal(&mut self, conn: Accepted) {
        let index = self.next % self.threads.len();
        self.next = self.next.wrapping_add(1);
        if self.threads[index].send(conn).is_err() {
            // Only if that thread's server has already ended: the connection is closed.
            tracing::warn!(
                thread = index,
                "a connection thread's server has stopped; connection closed"
            );
        }
    }
}
