//! A client's TCP connection. The HTTP request head is read under the handshake deadline and
//! parsed with httparse (so a head split over several writes, long headers or `Upgrade:websocket`
//! without a space route right), then replayed to the websocket handshake. After the handshake,
//! each message must arrive whole within the message deadline, counted from its first byte:
//! an idle client may wait as long as it likes, a stalled partial message may not.

use std::io::{self, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

/// The largest request head accepted (request line and headers).
pub const MAX_HEAD_BYTES: usize = 16 << 10;
const MAX_HEADERS: usize = 64;

/// Where a request goes.
#[derive(Debug, PartialEq)]
pub enum Route {
    Websocket,
    Health,
    NotFound,
    /// A head that is not HTTP, too long, or with too many headers: the status line to answer.
    Bad(&'static str),
}

pub struct Conn {
    tcp: TcpStream,
    /// The request head and anything read after it, replayed to the handshake.
    head: Vec<u8>,
    replayed: usize,
    /// Absolute deadline (the handshake).
    deadline: Option<Instant>,
    /// Per-message deadline after the handshake, and when the current message began.
    per_message: Option<Duration>,
    started: Option<Instant>,
}

fn timed_out(what: &str) -> io::Error {
    io::Error::new(io::ErrorKind::TimedOut, what.to_string())
}

impl Conn {
    pub fn new(tcp: TcpStream, handshake_timeout: Duration) -> Conn {
        Conn {
            tcp,
            head: Vec::new(),
            replayed: 0,
            deadline: Some(Instant::now() + handshake_timeout),
            per_message: None,
            started: None,
        }
    }

    /// Reads the request head (until the blank line) and says where it goes.
    pub fn read_head(&mut self) -> io::Result<Route> {
        let mut chunk = [0u8; 2048];
        loop {
            let mut headers = [httparse::EMPTY_HEADER; MAX_HEADERS];
            let mut req = httparse::Request::new(&mut headers);
            match req.parse(&self.head) {
                Ok(httparse::Status::Complete(_)) => return Ok(route(&req)),
                Ok(httparse::Status::Partial) if self.head.len() >= MAX_HEAD_BYTES => {
                    return Ok(Route::Bad("431 Request Header Fields Too Large"))
                }
                Ok(httparse::Status::Partial) => {}
                Err(httparse::Error::TooManyHeaders) => {
                    return Ok(Route::Bad("431 Request Header Fields Too Large"))
                }
                Err(_) => return Ok(Route::Bad("400 Bad Request")),
            }
            let want = chunk.len().min(MAX_HEAD_BYTES - self.head.len());
            let n = self.read_tcp(&mut chunk[..want])?;
            if n == 0 {
                return Err(io::Error::new(
                    io::ErrorKind::UnexpectedEof,
                    "connection closed during the request head",
                ));
            }
            self.head.extend_from_slice(&chunk[..n]);
        }
    }

    /// From now on: no absolute deadline; each message whole within `timeout` of its first
    /// byte, and no write blocked longer than that either.
    pub fn after_handshake(&mut self, timeout: Duration) -> io::Result<()> {
        self.deadline = None;
        self.per_message = Some(timeout);
        self.started = None;
        self.tcp.set_write_timeout(Some(timeout))
    }

    /// The message being read is complete: the next one's clock starts at its first byte.
    pub fn message_done(&mut self) {
        self.started = None;
    }

    fn read_tcp(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let until = self
            .deadline
            .or_else(|| Some(self.started? + self.per_message?));
        match until {
            Some(t) => {
                let left = t.saturating_duration_since(Instant::now());
                if left.is_zero() {
                    return Err(timed_out(if self.deadline.is_some() {
                        "handshake deadline passed"
                    } else {
                        "message deadline passed"
                    }));
                }
                self.tcp.set_read_timeout(Some(left))?;
            }
            None => self.tcp.set_read_timeout(None)?,
        }
        match self.tcp.read(buf) {
            Ok(n) => {
                if n > 0 && self.per_message.is_some() && self.started.is_none() {
                    self.started = Some(Instant::now());
                }
                Ok(n)
            }
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut
                ) =>
            {
                Err(timed_out(if self.deadline.is_some() {
                    "handshake deadline passed"
                } else {
                    "message deadline passed"
                }))
            }
            Err(e) => Err(e),
        }
    }

    /// Answers a plain HTTP request (in one write, so that the status line arrives whole).
    pub fn respond(&mut self, status: &str, body: &str) -> io::Result<()> {
        self.tcp.set_write_timeout(Some(Duration::from_secs(5)))?;
        let response = format!("HTTP/1.1 {status}\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}", body.len());
        self.tcp.write_all(response.as_bytes())?;
        self.tcp.flush()
    }

    /// Reads and discards what the client is still sending (the rest of an oversized message)
    /// for up to 5 s, so closing the socket does not reset the connection before the client
    /// has read the error frame (closing with unread data makes the kernel send a reset).
    pub fn drain_unread(&mut self) {
        let deadline = Instant::now() + Duration::from_secs(5);
        let _ = self.tcp.set_read_timeout(Some(Duration::from_millis(200)));
        let mut buf = vec![0u8; 64 << 10];
        while Instant::now() < deadline {
            match self.tcp.read(&mut buf) {
                Ok(0) => break,
                Ok(_) => continue,
                Err(e)
                    if matches!(
                        e.kind(),
                        io::ErrorKind::WouldBlock
                            | io::ErrorKind::TimedOut
                            | io::ErrorKind::Interrupted
                    ) =>
                {
                    continue
                }
                Err(_) => break,
            }
        }
    }
}

/// Whether header `name` lists `token` (comma-separated, any case, headers repeated or not).
fn has_token(req: &httparse::Request, name: &str, token: &str) -> bool {
    req.headers
        .iter()
        .filter(|h| h.name.eq_ignore_ascii_case(name))
        .filter_map(|h| std::str::from_utf8(h.value).ok())
        .any(|v| v.split(',').any(|t| t.trim().eq_ignore_ascii_case(token)))
}

fn route(req: &httparse::Request) -> Route {
    if has_token(req, "upgrade", "websocket") {
        return Route::Websocket;
    }
    let path = req.path.unwrap_or("").split('?').next().unwrap_or("");
    if matches!(req.method, Some("GET" | "HEAD")) && path == "/healthz" {
        Route::Health
    } else {
        Route::NotFound
    }
}

impl Read for Conn {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.replayed < self.head.len() {
            let n = buf.len().min(self.head.len() - self.replayed);
            buf[..n].copy_from_slice(&self.head[self.replayed..self.replayed + n]);
            self.replayed += n;
            return Ok(n);
        }
        self.read_tcp(buf)
    }
}

impl Write for Conn {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.tcp.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.tcp.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn route_of(head: &str) -> Route {
        let mut headers = [httparse::EMPTY_HEADER; MAX_HEADERS];
        let mut req = httparse::Request::new(&mut headers);
        assert!(req.parse(head.as_bytes()).unwrap().is_complete());
        route(&req)
    }

    #[test]
    fn routes_by_header_tokens_and_path() {
        assert_eq!(
            route_of("GET / HTTP/1.1\r\nUpgrade:websocket\r\nConnection: Upgrade\r\n\r\n"),
            Route::Websocket
        );
        assert_eq!(
            route_of("GET /x HTTP/1.1\r\nupgrade: h2c, WebSocket\r\n\r\n"),
            Route::Websocket
        );
        assert_eq!(
            route_of("GET /healthz HTTP/1.1\r\nhost: a\r\n\r\n"),
            Route::Health
        );
        assert_eq!(
            route_of("GET /healthz?probe=1 HTTP/1.1\r\n\r\n"),
            Route::Health
        );
        assert_eq!(route_of("POST /healthz HTTP/1.1\r\n\r\n"), Route::NotFound);
        assert_eq!(route_of("GET /healthzz HTTP/1.1\r\n\r\n"), Route::NotFound);
    }
}
