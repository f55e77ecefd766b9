//! A user-space CAN bus: a TCP hub that relays slcan frames between its clients, so the agent
//! and simulated drives (or python-can's `slcan` interface on `socket://HOST:PORT`) can share a
//! bus on a machine without SocketCAN. Every frame a client sends reaches every *other* client,
//! as on a real bus; commands (`S8`, `O`, `C`, …) are acknowledged with `\r`; a malformed line
//! is refused with BEL and relayed to nobody.
//!
//! Threads, not async: one per client, blocking reads; every write goes through the client list
//! under its lock (so lines never interleave), with a timeout (a client that does not read for
//! 200 ms is dropped rather than stalling the bus).
//!
//! ```no_run
//! let listener = std::net::TcpListener::bind("127.0.0.1:7000").unwrap();
//! let hub = torqued::edge::bus::hub::Hub::start(listener).unwrap();
//! println!("bus at {}", hub.addr());
//! hub.stop();
//! ```

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::canopen::slcan::{self, Item};

type Clients = Arc<Mutex<Vec<(u64, TcpStream)>>>;

fn lock(c: &Clients) -> MutexGuard<'_, Vec<(u64, TcpStream)>> {
    // Each operation is one push, retain or loop of writes: a poisoned list is still consistent.
    c.lock().unwrap_or_else(|p| p.into_inner())
}

/// A running hub.
pub struct Hub {
    addr: SocketAddr,
    stopping: Arc<AtomicBool>,
    accept: Option<JoinHandle<()>>,
    clients: Clients,
    /// Frames relayed so far (each counted once, however many clients got it).
    relayed: Arc<AtomicU64>,
}

impl Hub {
    /// Serves on `listener` until [`Hub::stop`] or drop.
    pub fn start(listener: TcpListener) -> std::io::Result<Self> {
        let addr = listener.local_addr()?;
        let stopping = Arc::new(AtomicBool::new(false));
        let clients: Clients = Arc::new(Mutex::new(Vec::new()));
        let relayed = Arc::new(AtomicU64::new(0));
        let accept = {
            let (stopping, clients, relayed) = (stopping.clone(), clients.clone(), relayed.clone());
            std::thread::Builder::new()
                .name("bus-hub-accept".into())
                .spawn(move || {
                    let mut next_id = 0u64;
                    for conn in listener.incoming() {
                        if stopping.load(Ordering::Acquire) {
                            return;
                        }
                        let Ok(conn) = conn else { continue };
                        let _ = conn.set_nodelay(true);
                        let _ = conn.set_write_timeout(Some(Duration::from_millis(200)));
                        let Ok(writer) = conn.try_clone() else {
                            continue;
                        };
                        next_id += 1;
                        let id = next_id;
                        lock(&clients).push((id, writer));
                        let (clients, relayed) = (clients.clone(), relayed.clone());
                        let _ = std::thread::Builder::new()
                            .name(format!("bus-hub-client-{id}"))
                            .spawn(move || serve_client(id, conn, &clients, &relayed));
                    }
                })?
        };
        Ok(Self {
            addr,
            stopping,
            accept: Some(accept),
            clients,
            relayed,
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Frames relayed so far.
    pub fn relayed(&self) -> u64 {
        self.relayed.load(Ordering::SeqCst)
    }

    /// Disconnects every client and stops accepting.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.stopping.store(true, Ordering::Release);
        // Wake the accept loop.
        let _ = TcpStream::connect(self.addr);
        if let Some(h) = self.accept.take() {
            let _ = h.join();
        }
        for (_, c) in lock(&self.clients).drain(..) {
            let _ = c.shutdown(std::net::Shutdown::Both);
        }
    }
}

impl Drop for Hub {
    fn drop(&mut self) {
        if self.accept.is_some() {
            self.shutdown();
        }
    }
}

/// Reads one client's lines until it disconnects; relays its frames, answers its commands.
fn serve_client(id: u64, mut conn: TcpStream, clients: &Clients, relayed: &AtomicU64) {
    let mut decoder = slcan::Decoder::default();
    let mut buf = [0u8; 4096];
    let mut line = String::with_capacity(32);
    loop {
        let n = match conn.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        let mut reply = Vec::new();
        for item in decoder.feed(&buf[..n]) {
            match item {
                Ok(Item::Frame(f)) => {
                    line.clear();
                    slcan::encode(&f, &mut line);
                    // Counted before it is sent, so whoever has received it sees the count.
                    relayed.fetch_add(1, Ordering::SeqCst);
                    let mut list = lock(clients);
                    // A client whose write fails or times out is dropped.
                    list.retain_mut(|(other, s)| {
                        *other == id || s.write_all(line.as_bytes()).is_ok()
                    });
                }
                Ok(Item::Command(_)) => reply.push(b'\r'),
                Ok(Item::Ack | Item::Refused | Item::Ignored(_)) => {}
                Err(_) => reply.push(0x07),
            }
        }
        if !reply.is_empty() {
            // Through the shared list, under its lock, so an ack never interleaves with a frame
            // another client's thread is relaying to this one.
            let mut list = lock(clients);
            let written = list
                .iter_mut()
                .find(|(other, _)| *other == id)
                .is_some_and(|(_, s)| s.write_all(&reply).is_ok());
            if !written {
                break;
            }
        }
    }
    lock(clients).retain(|(other, _)| *other != id);
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::BufRead;

    fn client(addr: SocketAddr) -> TcpStream {
        let s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        s
    }

    /// Reads until `n` bytes arrived.
    fn read_n(s: &mut TcpStream, n: usize) -> Vec<u8> {
        let mut out = vec![0u8; n];
        s.read_exact(&mut out).unwrap();
        out
    }

    /// Waits until the hub has `n` clients (the accept runs on its own thread).
    fn wait_for_clients(hub: &Hub, n: usize) {
        for _ in 0..2000 {
            if lock(&hub.clients).len() == n {
                return;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        panic!("the hub never had {n} clients");
    }

    #[test]
    fn frames_reach_every_other_client_and_commands_are_acknowledged() {
        let hub = Hub::start(TcpListener::bind("127.0.0.1:0").unwrap()).unwrap();
        let (mut a, mut b, mut c) = (client(hub.addr()), client(hub.addr()), client(hub.addr()));
        wait_for_clients(&hub, 3);
        a.write_all(b"C\rS8\rO\r").unwrap();
        assert_eq!(read_n(&mut a, 3), b"\r\r\r");
        a.write_all(b"t20140F00D204\r").unwrap();
        for s in [&mut b, &mut c] {
            let mut line = Vec::new();
            std::io::BufReader::new(s.try_clone().unwrap())
                .read_until(b'\r', &mut line)
                .unwrap();
            assert_eq!(line, b"t20140F00D204\r");
        }
        // The sender does not hear itself: its next bytes are the answer to its next command.
        a.write_all(b"V\r").unwrap();
        assert_eq!(read_n(&mut a, 1), b"\r");
        b.write_all(b"t7010\r").unwrap();
        assert_eq!(read_n(&mut a, 6), b"t7010\r");
        assert_eq!(read_n(&mut c, 6), b"t7010\r");
        assert_eq!(hub.relayed(), 2);
        hub.stop();
    }

    #[test]
    fn a_malformed_line_is_refused_and_relayed_to_nobody() {
        let hub = Hub::start(TcpListener::bind("127.0.0.1:0").unwrap()).unwrap();
        let (mut a, mut b) = (client(hub.addr()), client(hub.addr()));
        wait_for_clients(&hub, 2);
        a.write_all(b"t12\r").unwrap();
        assert_eq!(read_n(&mut a, 1), [0x07]);
        a.write_all(b"t0010\r").unwrap();
        assert_eq!(
            read_n(&mut b, 6),
            b"t0010\r",
            "only the good frame reached b"
        );
        assert_eq!(hub.relayed(), 1);
    }

    #[test]
    fn a_client_that_leaves_is_forgotten() {
        let hub = Hub::start(TcpListener::bind("127.0.0.1:0").unwrap()).unwrap();
        let (mut a, b) = (client(hub.addr()), client(hub.addr()));
        wait_for_clients(&hub, 2);
        drop(b);
        wait_for_clients(&hub, 1);
        a.write_all(b"t0010\r").unwrap();
        a.write_all(b"O\r").unwrap();
        assert_eq!(read_n(&mut a, 1), b"\r", "the hub still serves a");
    }
}
