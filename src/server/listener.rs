//! Where the server listens: a TCP address, or a Unix domain socket for an agent on the same
//! host (`--listen unix:/run/torqued/torqued.sock`), whose file permissions are its access
//! control (the socket is made mode 0660: the server's user and group).
//!
//! One connection type for both ([`Conn`]), so the server's stack is the same whatever the
//! transport; one server may listen on several ([`Listener::Many`]: TCP for remote clients and
//! a Unix socket for the agent beside it).

use std::io;
use std::path::{Path, PathBuf};
use std::pin::Pin;
use std::task::{Context, Poll};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream, UnixListener};

/// A bound listener.
pub enum Listener {
    Tcp(TcpListener),
    Unix(UnixListener),
    /// Several at once, their connections served alike.
    Many(Vec<Listener>),
}

impl From<TcpListener> for Listener {
    fn from(l: TcpListener) -> Self {
        Listener::Tcp(l)
    }
}

impl From<UnixListener> for Listener {
    fn from(l: UnixListener) -> Self {
        Listener::Unix(l)
    }
}

impl From<Vec<Listener>> for Listener {
    fn from(mut ls: Vec<Listener>) -> Self {
        match ls.len() {
            1 => ls.remove(0),
            _ => Listener::Many(ls),
        }
    }
}

/// Binds a Unix socket at `path` (a stale socket file there is replaced; any other file is
/// an error) with mode 0660.
pub fn bind_unix(path: &Path) -> io::Result<UnixListener> {
    use std::os::unix::fs::{FileTypeExt, PermissionsExt};
    match std::fs::symlink_metadata(path) {
        Ok(m) if m.file_type().is_socket() => std::fs::remove_file(path)?,
        Ok(_) => {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                format!("{} exists and is not a socket", path.display()),
            ))
        }
        Err(e) if e.kind() == io::ErrorKind::NotFound => {}
        Err(e) => return Err(e),
    }
    let l = UnixListener::bind(path)?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o660))?;
    Ok(l)
}

pub use crate::wire::unix_path;

impl Listener {
    /// The accepted connections (TCP ones with `TCP_NODELAY`: without it, small replies can wait
    /// ~40 ms for Nagle's algorithm), not yet on any runtime.
    pub fn incoming(self) -> impl futures_util::Stream<Item = io::Result<Accepted>> + Send {
        let mut leaves = Vec::new();
        self.flatten_into(&mut leaves);
        futures_util::stream::select_all(leaves.into_iter().map(|l| Box::pin(l.accepting())))
    }

    fn flatten_into(self, out: &mut Vec<Listener>) {
        match self {
            Listener::Many(ls) => ls.into_iter().for_each(|l| l.flatten_into(out)),
            leaf => out.push(leaf),
        }
    }

    /// One TCP or Unix listener's connections (a `Many` has been flattened: it yields none).
    fn accepting(self) -> impl futures_util::Stream<Item = io::Result<Accepted>> + Send {
        futures_util::stream::unfold(self, |l| async move {
            let conn = match &l {
                Listener::Tcp(t) => t.accept().await.and_then(|(s, _)| {
                    let _ = s.set_nodelay(true);
                    Ok(Accepted::Tcp(s.into_std()?))
                }),
                Listener::Unix(u) => u
                    .accept()
                    .await
                    .and_then(|(s, _)| Ok(Accepted::Unix(s.into_std()?))),
                Listener::Many(_) => return None,
            };
            Some((conn, l))
        })
    }
}

/// An accepted connection on its way to the thread that will serve it: a std socket
/// (non-blocking), since a tokio one belongs to the runtime that made it.
pub enum Accepted {
    Tcp(std::net::TcpStream),
    Unix(std::os::unix::net::UnixStream),
}

impl Accepted {
    /// On the current runtime (the serving thread's: called while it polls).
    pub fn into_conn(self) -> io::Result<Conn> {
        Ok(match self {
            Accepted::Tcp(s) => Conn::Tcp(TcpStream::from_std(s)?),
            Accepted::Unix(s) => Conn::Unix(crate::unix_stream::UnixStream::from_std(s)?),
        })
    }
}

/// One connection as the server serves it. A Unix one is woken for reading only
/// ([`crate::unix_stream`]): no wake-up each time the client reads a reply.
pub enum Conn {
    Tcp(TcpStream),
    Unix(crate::unix_stream::UnixStream),
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = ();
    fn connect_info(&self) -> Self::ConnectInfo {}
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Tcp(s) => Pin::new(s).poll_read(cx, buf),
            Conn::Unix(s) => Pin::new(s).poll_read(cx, buf),
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Conn::Tcp(s) => Pin::new(s).poll_write(cx, buf),
            Conn::Unix(s) => Pin::new(s).poll_write(cx, buf),
        }
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        match self.get_mut() {
            Conn::Tcp(s) => Pin::new(s).poll_write_vectored(cx, bufs),
            Conn::Unix(s) => Pin::new(s).poll_write_vectored(cx, bufs),
        }
    }

    fn is_write_vectored(&self) -> bool {
        match self {
            Conn::Tcp(s) => s.is_write_vectored(),
            Conn::Unix(s) => s.is_write_vectored(),
        }
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Tcp(s) => Pin::new(s).poll_flush(cx),
            Conn::Unix(s) => Pin::new(s).poll_flush(cx),
        }
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        match self.get_mut() {
            Conn::Tcp(s) => Pin::new(s).poll_shutdown(cx),
            Conn::Unix(s) => Pin::new(s).poll_shutdown(cx),
        }
    }
}

/// A `listen` setting: `HOST:PORT`, or `unix:PATH` for a Unix domain socket.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ListenAddr {
    Tcp(std::net::SocketAddr),
    Unix(PathBuf),
}

impl std::str::FromStr for ListenAddr {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if let Some(path) = unix_path(s) {
            return Ok(ListenAddr::Unix(path));
        }
        s.parse()
            .map(ListenAddr::Tcp)
            .map_err(|_| format!("'{s}': want HOST:PORT or unix:PATH"))
    }
}

impl std::fmt::Display for ListenAddr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ListenAddr::Tcp(a) => write!(f, "{a}"),
            ListenAddr::Unix(p) => write!(f, "unix:{}", p.display()),
        }
    }
}

impl<'de> serde::Deserialize<'de> for ListenAddr {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl ListenAddr {
    /// Reachable from other hosts: a TCP address that is not loopback (a Unix socket never is).
    pub fn is_exposed(&self) -> bool {
        matches!(self, ListenAddr::Tcp(a) if !a.ip().is_loopback())
    }

    /// Binds it: the listener and the address it is on (an ephemeral port resolved).
    pub async fn bind(&self) -> io::Result<(Listener, String)> {
        match self {
            ListenAddr::Tcp(a) => {
                let l = TcpListener::bind(a).await?;
                let local = l.local_addr()?;
                Ok((Listener::Tcp(l), local.to_string()))
            }
            ListenAddr::Unix(p) => Ok((Listener::Unix(bind_unix(p)?), self.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn listen_addresses_parse_and_print_back() {
        let t: ListenAddr = "127.0.0.1:50051".parse().unwrap();
        assert_eq!(t.to_string(), "127.0.0.1:50051");
        assert!(!t.is_exposed());
        assert!("0.0.0.0:1".parse::<ListenAddr>().unwrap().is_exposed());
        let u: ListenAddr = "unix:/run/torqued/torqued.sock".parse().unwrap();
        assert_eq!(u, ListenAddr::Unix("/run/torqued/torqued.sock".into()));
        assert_eq!(u.to_string(), "unix:/run/torqued/torqued.sock");
        assert!(!u.is_exposed());
        assert!("unix:".parse::<ListenAddr>().is_err());
        assert!("nowhere"
            .parse::<ListenAddr>()
            .unwrap_err()
            .contains("unix:PATH"));
    }
}
