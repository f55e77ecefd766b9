//! CAN transports for the edge agent behind one small trait, [`CanBus`]: send a frame, receive
//! one with a timeout. The protocol code (`canopen`, `drive`, the agent's cycle) knows only the
//! trait; the adapters here do the I/O:
//!
//! - [`SlcanBus`] over TCP ([`SlcanBus::tcp`]: the user-space [`crate::edge::bus::hub`], or a
//!   serial-to-TCP bridge) or over a serial device ([`SlcanBus::serial`]: a USB adapter such as a
//!   CANable speaking Lawicel ASCII);
//! - [`crate::edge::bus::sim::SimBus`]: simulated EPOS4 drives on the plant simulator, in process;
//! - [`SocketCanBus`]: Linux SocketCAN (the `socketcan` crate), for real deployments. This
//!   machine's kernel has no SocketCAN: the frame conversions are unit-tested here, the socket
//!   itself has not run on a live bus yet (docs/edge.md).
//!
//! Sending and receiving do not allocate once a transport is open (the line buffer and the
//! frame queue are reserved up front).
//!
//! ```no_run
//! use std::time::Duration;
//! use torqued::edge::bus::{CanBus, SlcanBus};
//! use torqued::canopen::sync_frame;
//! let mut bus = SlcanBus::tcp("127.0.0.1:7000", 1_000_000).unwrap();
//! bus.send(&sync_frame()).unwrap();
//! let reply = bus.recv(Duration::from_millis(2)).unwrap();
//! ```

pub mod hub;
pub mod sim;

use std::collections::VecDeque;
use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use crate::canopen::slcan::{self, Decoder, Item};
use crate::canopen::CanFrame;

/// Why a transport failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BusError {
    #[error("{what}: {reason}")]
    Io { what: String, reason: String },
    #[error("the CAN controller is bus-off")]
    BusOff,
    #[error("the transport was closed by its other end")]
    Closed,
    #[error("{0}")]
    Config(String),
}

/// One CAN bus, as the agent's cycle thread uses it.
pub trait CanBus: Send {
    /// Queues one frame for the bus.
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError>;
    /// The next received frame, waiting at most `timeout` (`Duration::ZERO`: only what is
    /// already there). `Ok(None)`: nothing arrived in time.
    fn recv(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError>;
    /// Lines or frames the transport could not use so far (malformed, refused).
    fn errors(&self) -> u64 {
        0
    }
}

/// A byte stream that waits for input, and for room for output, with a timeout.
pub trait ByteStream: Read + Write + Send {
    /// Reads what is there, waiting at most `timeout`; `Ok(0)` on timeout.
    fn read_timeout(&mut self, buf: &mut [u8], timeout: Duration) -> std::io::Result<usize>;
    /// Writes what the stream takes (at least one byte), waiting at most `timeout` for room;
    /// an error of kind `TimedOut` when it took nothing in time.
    fn write_timeout(&mut self, buf: &[u8], timeout: Duration) -> std::io::Result<usize>;
}

/// Waits until `fd` is readable or `timeout` passes (`ppoll(2)`: nanosecond timeouts, where
/// SO_RCVTIMEO and `poll` round up to a jiffy or a millisecond). `Ok(false)` on timeout.
fn wait_readable(fd: std::os::fd::RawFd, timeout: Duration) -> std::io::Result<bool> {
    wait_for(fd, libc::POLLIN, timeout)
}

/// Waits until `fd` can take more bytes or `timeout` passes; `Ok(false)` on timeout.
fn wait_writable(fd: std::os::fd::RawFd, timeout: Duration) -> std::io::Result<bool> {
    wait_for(fd, libc::POLLOUT, timeout)
}

fn wait_for(
    fd: std::os::fd::RawFd,
    events: libc::c_short,
    timeout: Duration,
) -> std::io::Result<bool> {
    let mut pfd = libc::pollfd {
        fd,
        events,
        revents: 0,
    };
    let ts = libc::timespec {
        tv_sec: timeout.as_secs().min(i32::MAX as u64) as libc::time_t,
        tv_nsec: libc::c_long::from(timeout.subsec_nanos() as i32),
    };
    loop {
        // SAFETY: one valid pollfd and timespec for the duration of the call; no signal mask.
        let ready = unsafe { libc::ppoll(&mut pfd, 1, &ts, std::ptr::null()) };
        if ready < 0 {
            let e = std::io::Error::last_os_error();
            if e.kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return Err(e);
        }
        return Ok(ready > 0);
    }
}

/// Reads once from a non-blocking `fd` that is readable within `timeout`; `Ok(0)` on timeout.
fn read_within(
    fd: std::os::fd::RawFd,
    r: &mut impl Read,
    buf: &mut [u8],
    timeout: Duration,
) -> std::io::Result<usize> {
    if !wait_readable(fd, timeout)? {
        return Ok(0);
    }
    match r.read(buf) {
        Ok(0) => Err(std::io::ErrorKind::UnexpectedEof.into()),
        // Readable, yet nothing (another reader, a spurious wake-up): as a timeout.
        Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => Ok(0),
        r => r,
    }
}

/// Writes what a non-blocking `fd` takes, waiting at most `timeout` for it to take anything:
/// a blocking write to a peer that has stopped reading would wait for ever.
fn write_within(
    fd: std::os::fd::RawFd,
    w: &mut impl Write,
    buf: &[u8],
    timeout: Duration,
) -> std::io::Result<usize> {
    let deadline = Instant::now() + timeout;
    loop {
        match w.write(buf) {
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() || !wait_writable(fd, left)? {
                    return Err(std::io::ErrorKind::TimedOut.into());
                }
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            r => return r,
        }
    }
}

impl ByteStream for TcpStream {
    fn read_timeout(&mut self, buf: &mut [u8], timeout: Duration) -> std::io::Result<usize> {
        use std::os::fd::AsRawFd;
        read_within(self.as_raw_fd(), self, buf, timeout)
    }

    fn write_timeout(&mut self, buf: &[u8], timeout: Duration) -> std::io::Result<usize> {
        use std::os::fd::AsRawFd;
        write_within(self.as_raw_fd(), self, buf, timeout)
    }
}

/// A serial device in raw mode (8N1, no echo, no line discipline), read with `poll(2)`.
pub struct SerialPort {
    file: std::fs::File,
}

impl SerialPort {
    /// Opens `path` and puts it in raw mode. USB CDC adapters ignore the baud rate; it is set to
    /// 115200 for the ones that do not.
    pub fn open(path: &str) -> std::io::Result<Self> {
        use std::os::fd::AsRawFd;
        use std::os::unix::fs::OpenOptionsExt;
        // Non-blocking, so a write waits only as long as `write_timeout` says (and the open
        // does not wait for a modem's carrier).
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)?;
        let fd = file.as_raw_fd();
        // SAFETY: `fd` is open for the whole block; `tio` is a plain C struct that tcgetattr
        // fills before anything reads it.
        unsafe {
            let mut tio: libc::termios = std::mem::zeroed();
            if libc::tcgetattr(fd, &mut tio) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            libc::cfmakeraw(&mut tio);
            libc::cfsetspeed(&mut tio, libc::B115200);
            tio.c_cc[libc::VMIN] = 0;
            tio.c_cc[libc::VTIME] = 0;
            if libc::tcsetattr(fd, libc::TCSANOW, &tio) != 0 {
                return Err(std::io::Error::last_os_error());
            }
        }
        Ok(Self { file })
    }
}

impl Read for SerialPort {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        self.file.read(buf)
    }
}

impl Write for SerialPort {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.file.write(buf)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

impl ByteStream for SerialPort {
    fn read_timeout(&mut self, buf: &mut [u8], timeout: Duration) -> std::io::Result<usize> {
        use std::os::fd::AsRawFd;
        read_within(self.file.as_raw_fd(), &mut self.file, buf, timeout)
    }

    fn write_timeout(&mut self, buf: &[u8], timeout: Duration) -> std::io::Result<usize> {
        use std::os::fd::AsRawFd;
        write_within(self.file.as_raw_fd(), &mut self.file, buf, timeout)
    }
}

/// slcan (Lawicel ASCII) over any [`ByteStream`].
pub struct SlcanBus<S: ByteStream> {
    what: String,
    stream: S,
    decoder: Decoder,
    line: String,
    /// The rest of a line a send's deadline cut short: it goes out before the next line, so
    /// the adapter never sees two lines spliced into one.
    unsent: String,
    /// A send missed its deadline and none has gone out whole since: sends only try.
    congested: bool,
    queue: VecDeque<CanFrame>,
    read_buf: [u8; 512],
    errors: u64,
}

/// Frames decoded but not yet taken; beyond this the oldest are dropped (and counted).
const QUEUE: usize = 1024;
/// The longest slcan line (`T`, 8 id digits, the length, 16 data digits, CR) and then some.
const LINE_CAPACITY: usize = 64;

/// How long one send may wait for the transport to take its line. A healthy transport takes
/// it at once (the kernel's buffers hold KiB, a cycle sends a few hundred bytes), so waiting at
/// all means the adapter or its TCP peer has stopped reading. Half the default 500 Hz period:
/// the cycle still ends in time, and turns the error into a stop (bus fault). Once one send
/// has missed it, the following ones do not wait (a stuck transport costs the cycle one
/// deadline, not one per frame) until a line goes out whole again.
pub const SEND_TIMEOUT: Duration = Duration::from_millis(1);
/// How long the open commands may wait for the transport (once, before any cycle).
const OPEN_TIMEOUT: Duration = Duration::from_secs(1);

/// An I/O failure of `what` (the transport, as errors name it).
fn io_error(what: &str) -> impl Fn(std::io::Error) -> BusError + '_ {
    move |e| BusError::Io {
        what: what.to_string(),
        reason: e.to_string(),
    }
}

impl SlcanBus<TcpStream> {
    /// Connects to `address` (`host:port`) and opens the channel at `bitrate`.
    pub fn tcp(address: &str, bitrate: u32) -> Result<Self, BusError> {
        let what = format!("slcan over TCP {address}");
        let stream = TcpStream::connect(address).map_err(io_error(&what))?;
        // One frame per segment, now: the cycle is latency-bound.
        let _ = stream.set_nodelay(true);
        // Reads and writes wait only as long as their timeouts say (`ByteStream`).
        stream.set_nonblocking(true).map_err(io_error(&what))?;
        Self::open(what, stream, bitrate)
    }
}

impl SlcanBus<SerialPort> {
    /// Opens the serial device and the channel at `bitrate`.
    pub fn serial(device: &str, bitrate: u32) -> Result<Self, BusError> {
        let what = format!("slcan on {device}");
        let port = SerialPort::open(device).map_err(io_error(&what))?;
        Self::open(what, port, bitrate)
    }
}

impl<S: ByteStream> SlcanBus<S> {
    /// Sends close, the bit rate and open (`C`, `Sn`, `O`), as adapters want after a reset;
    /// their acknowledgements are read and dropped by [`CanBus::recv`].
    pub fn open(what: String, stream: S, bitrate: u32) -> Result<Self, BusError> {
        let rate = slcan::bitrate_command(bitrate).ok_or_else(|| {
            BusError::Config(format!("{what}: no slcan command for {bitrate} bit/s"))
        })?;
        let mut bus = Self {
            what,
            stream,
            decoder: Decoder::default(),
            line: String::with_capacity(LINE_CAPACITY),
            unsent: String::with_capacity(LINE_CAPACITY),
            congested: false,
            queue: VecDeque::with_capacity(QUEUE),
            read_buf: [0; 512],
            errors: 0,
        };
        for cmd in ["C\r", rate, "O\r"] {
            bus.write_until(cmd.as_bytes(), Instant::now() + OPEN_TIMEOUT)
                .1?;
        }
        Ok(bus)
    }

    fn io(&self, e: std::io::Error) -> BusError {
        if e.kind() == std::io::ErrorKind::UnexpectedEof {
            BusError::Closed
        } else {
            BusError::Io {
                what: self.what.clone(),
                reason: e.to_string(),
            }
        }
    }

    /// Writes `bytes` until `deadline`: how many went out, and what stopped the rest.
    fn write_until(&mut self, bytes: &[u8], deadline: Instant) -> (usize, Result<(), BusError>) {
        let mut done = 0;
        while done < bytes.len() {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.stream.write_timeout(&bytes[done..], left) {
                Ok(0) => return (done, Err(self.io(std::io::ErrorKind::WriteZero.into()))),
                Ok(n) => done += n,
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {
                    let reason = "send timed out: the adapter or its peer is not reading".into();
                    let what = self.what.clone();
                    return (done, Err(BusError::Io { what, reason }));
                }
                Err(e) => return (done, Err(self.io(e))),
            }
        }
        (done, Ok(()))
    }

    /// Reads once (waiting at most `timeout`) and queues the frames decoded.
    fn fill(&mut self, timeout: Duration) -> Result<(), BusError> {
        let n = self
            .stream
            .read_timeout(&mut self.read_buf, timeout)
            .map_err(|e| self.io(e))?;
        for item in self.decoder.feed(&self.read_buf[..n]) {
            match item {
                Ok(Item::Frame(f)) => {
                    if self.queue.len() == QUEUE {
                        self.queue.pop_front();
                        self.errors += 1;
                    }
                    self.queue.push_back(f);
                }
                Ok(Item::Ack | Item::Ignored(_) | Item::Command(_)) => {}
                Ok(Item::Refused) | Err(_) => self.errors += 1,
            }
        }
        Ok(())
    }
}

impl<S: ByteStream> CanBus for SlcanBus<S> {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        let wait = if self.congested {
            Duration::ZERO
        } else {
            SEND_TIMEOUT
        };
        let deadline = Instant::now() + wait;
        let mut unsent = std::mem::take(&mut self.unsent);
        let (n, r) = self.write_until(unsent.as_bytes(), deadline);
        unsent.drain(..n);
        self.unsent = unsent;
        if let Err(e) = r {
            // This frame is dropped whole: the line before it is not finished yet.
            self.congested = true;
            return Err(e);
        }
        let mut line = std::mem::take(&mut self.line);
        line.clear();
        slcan::encode(frame, &mut line);
        let (n, r) = self.write_until(line.as_bytes(), deadline);
        if r.is_err() && n > 0 {
            // slcan lines are ASCII: any byte count is a char boundary. Within capacity: at
            // most one line is ever left unsent.
            self.unsent.push_str(&line[n..]);
        }
        self.line = line;
        self.congested = r.is_err();
        r
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(f) = self.queue.pop_front() {
                return Ok(Some(f));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            self.fill(left)?;
            if self.queue.is_empty() && Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    fn errors(&self) -> u64 {
        self.errors
    }
}

/// Linux SocketCAN (`interface = "can0"`): raw CAN frames, error frames on (bus-off is reported
/// as [`BusError::BusOff`]).
pub struct SocketCanBus {
    interface: String,
    socket: socketcan::CanSocket,
    errors: u64,
}

/// What a SocketCAN frame is to the agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Received {
    Frame(CanFrame),
    /// Extended or remote frames: CANopen here uses neither.
    Ignored,
    /// An error frame: the controller went bus-off.
    BusOff,
    /// Another error frame (arbitration, protocol violation, …): counted.
    Error,
}

/// Our frame as a SocketCAN frame.
pub fn to_socketcan(f: &CanFrame) -> Option<socketcan::CanFrame> {
    use socketcan::EmbeddedFrame;
    let id = socketcan::StandardId::new(f.id())?;
    socketcan::CanFrame::new(id, f.data())
}

/// A SocketCAN frame as ours.
pub fn from_socketcan(f: &socketcan::CanFrame) -> Received {
    use socketcan::{CanError, EmbeddedFrame, Id};
    match f {
        socketcan::CanFrame::Data(d) => match d.id() {
            Id::Standard(id) => {
                CanFrame::new(id.as_raw(), d.data()).map_or(Received::Ignored, Received::Frame)
            }
            Id::Extended(_) => Received::Ignored,
        },
        socketcan::CanFrame::Remote(_) => Received::Ignored,
        socketcan::CanFrame::Error(e) => match CanError::from(*e) {
            CanError::BusOff => Received::BusOff,
            _ => Received::Error,
        },
    }
}

impl SocketCanBus {
    pub fn open(interface: &str) -> Result<Self, BusError> {
        use socketcan::{Socket, SocketOptions};
        let io = |e: std::io::Error| BusError::Io {
            what: format!("SocketCAN {interface}"),
            reason: format!(
                "{e} (is the interface up? `ip link set {interface} up type can bitrate …`)"
            ),
        };
        let socket = socketcan::CanSocket::open(interface).map_err(io)?;
        socket.set_error_filter_accept_all().map_err(io)?;
        Ok(Self {
            interface: interface.to_string(),
            socket,
            errors: 0,
        })
    }
}

impl CanBus for SocketCanBus {
    fn send(&mut self, frame: &CanFrame) -> Result<(), BusError> {
        use socketcan::Socket;
        let f = to_socketcan(frame)
            .ok_or_else(|| BusError::Config(format!("{frame:?}: not a standard frame")))?;
        self.socket.write_frame(&f).map_err(|e| {
            if e.raw_os_error() == Some(libc::ENETDOWN) {
                BusError::BusOff
            } else {
                BusError::Io {
                    what: format!("SocketCAN {}", self.interface),
                    reason: e.to_string(),
                }
            }
        })
    }

    fn recv(&mut self, timeout: Duration) -> Result<Option<CanFrame>, BusError> {
        use socketcan::Socket;
        use std::os::fd::AsRawFd;
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let io = |e: std::io::Error| BusError::Io {
                what: format!("SocketCAN {}", self.interface),
                reason: e.to_string(),
            };
            if !wait_readable(self.socket.as_raw_fd(), left).map_err(io)? {
                return Ok(None);
            }
            match from_socketcan(&self.socket.read_frame().map_err(io)?) {
                Received::Frame(f) => return Ok(Some(f)),
                Received::BusOff => return Err(BusError::BusOff),
                Received::Error => self.errors += 1,
                Received::Ignored => {}
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    fn errors(&self) -> u64 {
        self.errors
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::edge::bus::hub::Hub;

    #[test]
    fn socketcan_frames_convert_both_ways() {
        for (id, data) in [
            (0x000u16, &[0x82u8, 0x01][..]),
            (0x080, &[][..]),
            (0x201, &[0x0F, 0x00, 0xD2, 0x04][..]),
            (0x7FF, &[1, 2, 3, 4, 5, 6, 7, 8][..]),
        ] {
            let f = CanFrame::new(id, data).unwrap();
            let s = to_socketcan(&f).unwrap();
            assert_eq!(from_socketcan(&s), Received::Frame(f));
        }
        use socketcan::EmbeddedFrame;
        let ext =
            socketcan::CanFrame::new(socketcan::ExtendedId::new(0x1234).unwrap(), &[1]).unwrap();
        assert_eq!(from_socketcan(&ext), Received::Ignored);
        let remote =
            socketcan::CanFrame::new_remote(socketcan::StandardId::new(0x701).unwrap(), 1).unwrap();
        assert_eq!(from_socketcan(&remote), Received::Ignored);
    }

    #[test]
    fn socketcan_error_frames_report_bus_off() {
        let bus_off = socketcan::CanErrorFrame::new_error(0x0040, &[]).unwrap();
        assert_eq!(from_socketcan(&bus_off.into()), Received::BusOff);
        let lost_arbitration = socketcan::CanErrorFrame::new_error(0x0002, &[3]).unwrap();
        assert_eq!(from_socketcan(&lost_arbitration.into()), Received::Error);
    }

    #[test]
    fn socketcan_on_a_kernel_without_it_is_a_clear_error() {
        // No machine has this interface (and this one has no SocketCAN at all): the error
        // names it and says what to check.
        let e = SocketCanBus::open("torqued-test0").err().unwrap();
        assert!(e.to_string().contains("SocketCAN torqued-test0"), "{e}");
        assert!(e.to_string().contains("is the interface up?"), "{e}");
    }

    #[test]
    fn two_slcan_clients_exchange_frames_through_the_hub() {
        let hub = Hub::start(std::net::TcpListener::bind("127.0.0.1:0").unwrap()).unwrap();
        let addr = hub.addr().to_string();
        let mut a = SlcanBus::tcp(&addr, 1_000_000).unwrap();
        let mut b = SlcanBus::tcp(&addr, 1_000_000).unwrap();
        // Both are connected once the hub has acknowledged their open commands.
        let f = CanFrame::new(0x201, &[1, 2, 3, 4]).unwrap();
        let mut got = None;
        for _ in 0..50 {
            a.send(&f).unwrap();
            got = b.recv(Duration::from_millis(100)).unwrap();
            if got.is_some() {
                break;
            }
        }
        assert_eq!(got, Some(f));
        assert_eq!(a.errors() + b.errors(), 0);
        assert_eq!(
            a.recv(Duration::ZERO).unwrap(),
            None,
            "no echo to the sender"
        );
        hub.stop();
    }

    #[test]
    fn an_unknown_bitrate_is_refused() {
        let hub = Hub::start(std::net::TcpListener::bind("127.0.0.1:0").unwrap()).unwrap();
        let e = SlcanBus::tcp(&hub.addr().to_string(), 123_456)
            .err()
            .unwrap();
        assert!(matches!(e, BusError::Config(_)), "{e}");
    }

    /// Sends `frame` on `bus` until one fails (on a thread, so a send that blocks cannot hang
    /// the test); the failure, the number of sends before it, and the slowest send. `unblock`
    /// runs when no send failed within 20 s (so the thread's send can return).
    fn send_until_refused<S: ByteStream + 'static>(
        mut bus: SlcanBus<S>,
        unblock: impl FnOnce(),
    ) -> (SlcanBus<S>, BusError, u64, Duration) {
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let f = CanFrame::new(0x201, &[1, 2, 3, 4]).unwrap();
            let mut slowest = Duration::ZERO;
            for sent in 0..10_000_000u64 {
                let t = Instant::now();
                let r = bus.send(&f);
                slowest = slowest.max(t.elapsed());
                if let Err(e) = r {
                    let _ = tx.send((bus, e, sent, slowest));
                    return;
                }
            }
        });
        match rx.recv_timeout(Duration::from_secs(20)) {
            Ok(got) => got,
            Err(_) => {
                unblock();
                panic!("no send failed within 20 s: a send blocked (or the buffers never filled)");
            }
        }
    }

    /// The send's error is the deadline's, and no send waited much longer than it (the
    /// margin is for a loaded machine).
    fn assert_refused_in_time(e: &BusError, sent: u64, slowest: Duration) {
        assert!(sent > 0, "the first send already failed: {e}");
        assert!(
            matches!(e, BusError::Io { reason, .. } if reason.contains("send timed out")),
            "{e}"
        );
        assert!(
            slowest < SEND_TIMEOUT + Duration::from_millis(200),
            "a send took {slowest:?}, its deadline is {SEND_TIMEOUT:?}"
        );
    }

    #[test]
    fn a_send_to_a_tcp_peer_that_never_reads_fails_within_its_deadline() {
        use std::os::fd::AsRawFd;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        // A small window (inherited by the accepted socket), so the buffers fill quickly.
        let small: libc::c_int = 4096;
        // SAFETY: a valid socket and an int option of the size given.
        let set = unsafe {
            libc::setsockopt(
                listener.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&small as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            )
        };
        assert_eq!(set, 0);
        let bus = SlcanBus::tcp(&listener.local_addr().unwrap().to_string(), 1_000_000).unwrap();
        // Accepted, and never read.
        let (peer, _) = listener.accept().unwrap();
        let (_bus, e, sent, slowest) = send_until_refused(bus, move || drop(peer));
        assert_refused_in_time(&e, sent, slowest);
    }

    #[test]
    fn a_send_to_a_serial_adapter_that_never_reads_fails_within_its_deadline() {
        use std::os::fd::FromRawFd;
        // SAFETY: posix_openpt/grantpt/unlockpt/ptsname on a fresh descriptor we own.
        let (master, path) = unsafe {
            let fd = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
            assert!(fd >= 0);
            assert_eq!(libc::grantpt(fd), 0);
            assert_eq!(libc::unlockpt(fd), 0);
            let name = std::ffi::CStr::from_ptr(libc::ptsname(fd))
                .to_string_lossy()
                .into_owned();
            (std::fs::File::from_raw_fd(fd), name)
        };
        let bus = SlcanBus::serial(&path, 500_000).unwrap();
        // The adapter's end stays open and is never read.
        let reader = master.try_clone().unwrap();
        let (mut bus, e, sent, slowest) = send_until_refused(bus, move || drop(master));
        assert_refused_in_time(&e, sent, slowest);
        // The adapter reads again: the line cut short is finished before the next one, and
        // the adapter sees whole lines only.
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut reader = reader;
            let mut got = Vec::new();
            let mut buf = [0u8; 4096];
            while !got.ends_with(b"t0800\r") {
                match reader.read(&mut buf) {
                    Ok(n) if n > 0 => got.extend_from_slice(&buf[..n]),
                    _ => break,
                }
            }
            let _ = tx.send(got);
        });
        let sync = CanFrame::new(0x080, &[]).unwrap();
        let until = Instant::now() + Duration::from_secs(10);
        while bus.send(&sync).is_err() {
            assert!(
                Instant::now() < until,
                "the transport never took a line again"
            );
            std::thread::sleep(Duration::from_millis(1));
        }
        let got = rx.recv_timeout(Duration::from_secs(10)).unwrap();
        let text = String::from_utf8(got).unwrap();
        let lines: Vec<&str> = text
            .strip_prefix("C\rS6\rO\r")
            .unwrap()
            .split_terminator('\r')
            .collect();
        assert!(
            lines.len() as u64 >= sent,
            "{} lines, {sent} sent",
            lines.len()
        );
        for l in &lines {
            assert!(
                *l == "t201401020304" || *l == "t0800",
                "a spliced line: {l:?}"
            );
        }
    }

    #[test]
    fn slcan_over_a_pseudo_terminal() {
        // A pty is a serial device without hardware: the agent's end opens the slave by path,
        // the test plays the adapter on the master.
        use std::os::fd::FromRawFd;
        // SAFETY: posix_openpt/grantpt/unlockpt/ptsname on a fresh descriptor we own.
        let (mut master, path) = unsafe {
            let fd = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
            assert!(fd >= 0);
            assert_eq!(libc::grantpt(fd), 0);
            assert_eq!(libc::unlockpt(fd), 0);
            let name = std::ffi::CStr::from_ptr(libc::ptsname(fd))
                .to_string_lossy()
                .into_owned();
            (std::fs::File::from_raw_fd(fd), name)
        };
        let mut bus = SlcanBus::serial(&path, 500_000).unwrap();
        let mut opened = [0u8; 7];
        master.read_exact(&mut opened).unwrap();
        assert_eq!(&opened, b"C\rS6\rO\r");
        master.write_all(b"\r\r\rt701105\r").unwrap();
        let f = bus.recv(Duration::from_secs(5)).unwrap();
        assert_eq!(f, Some(CanFrame::new(0x701, &[0x05]).unwrap()));
        bus.send(&CanFrame::new(0x080, &[]).unwrap()).unwrap();
        let mut sync = [0u8; 6];
        master.read_exact(&mut sync).unwrap();
        assert_eq!(&sync, b"t0800\r");
        assert_eq!(bus.recv(Duration::from_millis(10)).unwrap(), None);
    }
}
