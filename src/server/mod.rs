//! Policy server speaking the openpi websocket + msgpack protocol, so openpi clients work
//! unchanged: on connect the server sends a metadata map; each request is a msgpack map with
//! `observation/image` (uint8 H×W×3 as an openpi ndarray: `{__ndarray__, data, dtype, shape}`)
//! and `prompt`; the reply is `{actions: float32 (rows, act_dim), server_timing: {infer_ms,
//! prev_total_ms}}`, with [`Policy::actions_per_call`] rows, the metadata's `chunk_size`.
//! `{reset: true}` (or a new prompt) starts a new episode; openpi's client `reset()` sends
//! nothing. `GET /healthz` answers 200. Requests from all clients go to one GPU worker in
//! arrival order; each client has its own episode state. A bad request gets a text frame saying
//! what is wrong, then the connection closes; other clients are not affected.
//!
//! Every client is bounded: its request head and handshake by a deadline, each message by a
//! size and a deadline counted from its first byte, its decoding by its wire size
//! (`request.rs`), and the clients at once by a connection limit.

mod conn;
pub mod request;

use crate::error::{Error, Result};
use crate::image::RgbImage;
use crate::pipelines::policy::{Episode, Policy};
use conn::{Conn, Route};
use rmpv::Value;
use std::collections::HashMap;
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tungstenite::protocol::frame::coding::CloseCode;
use tungstenite::protocol::{CloseFrame, WebSocketConfig};
use tungstenite::Message;

#[derive(Clone, Debug)]
pub struct ServerOptions {
    pub host: String,
    pub port: u16,
    /// Clients must send `Authorization: Api-Key KEY` (as openpi's client does with `api_key`).
    pub api_key: Option<String>,
    pub max_message_bytes: usize,
    /// Largest accepted image side, in pixels.
    pub max_image_side: usize,
    /// From accepting a connection to the end of its websocket handshake.
    pub handshake_timeout: Duration,
    /// From a message's first byte to its last (time spent in the GPU queue does not count).
    pub message_timeout: Duration,
    /// Connections served at once; one more gets `503` and is closed.
    pub max_connections: usize,
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            host: "127.0.0.1".into(),
            port: 8000,
            api_key: None,
            max_message_bytes: 32 << 20,
            max_image_side: 4096,
            handshake_timeout: Duration::from_secs(10),
            message_timeout: Duration::from_secs(30),
            max_connections: 64,
        }
    }
}

impl ServerOptions {
    /// Checks every option, so that a bad one fails before a model is loaded.
    pub fn validate(&self) -> Result<()> {
        let positive = |v: usize, flag: &str| {
            if v == 0 {
                Err(Error::input(format!("{flag} must be at least 1")))
            } else {
                Ok(())
            }
        };
        positive(self.max_message_bytes, "--max-message-bytes")?;
        positive(self.max_image_side, "--max-image-side")?;
        positive(self.max_connections, "--max-connections")?;
        for (d, flag) in [
            (self.handshake_timeout, "--handshake-timeout"),
            (self.message_timeout, "--message-timeout"),
        ] {
            if d.is_zero() {
                return Err(Error::input(format!("{flag} must be more than 0 seconds")));
            }
        }
        if self
            .api_key
            .as_deref()
            .is_some_and(|k| k.is_empty() || k.chars().any(char::is_whitespace))
        {
            return Err(Error::input(
                "--api-key must be non-empty and without white space",
            ));
        }
        Ok(())
    }
}

/// Validates the options and binds the listening socket (before a model loads, so that a bad
/// host or a port in use is reported at once).
pub fn bind(opts: &ServerOptions) -> Result<TcpListener> {
    opts.validate()?;
    let addrs: Vec<SocketAddr> = (opts.host.as_str(), opts.port)
        .to_socket_addrs()
        .map_err(|e| Error::input(format!("--host {}: {e}", opts.host)))?
        .collect();
    TcpListener::bind(&addrs[..])
        .map_err(|e| Error::input(format!("cannot listen on {}:{}: {e}", opts.host, opts.port)))
}

enum Job {
    Infer {
        conn: u64,
        image: RgbImage,
        prompt: String,
        reply: mpsc::Sender<Result<(Vec<Vec<f32>>, f64)>>,
    },
    Reset {
        conn: u64,
    },
    Closed {
        conn: u64,
    },
}

/// An openpi ndarray (keys as bytes, like msgpack_numpy) of f32 rows.
fn ndarray_f32(rows: &[Vec<f32>]) -> Value {
    let cols = rows.first().map_or(0, Vec::len);
    let data: Vec<u8> = rows
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(vec![
                Value::from(rows.len() as u64),
                Value::from(cols as u64),
            ]),
        ),
    ])
}

fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

/// `Authorization: Api-Key KEY`: the scheme in any case (as HTTP auth schemes match), the key
/// compared in constant time.
fn authorized(header: Option<&str>, key: &str) -> bool {
    use subtle::ConstantTimeEq;
    let Some((scheme, given)) = header.and_then(|h| h.trim().split_once(char::is_whitespace))
    else {
        return false;
    };
    scheme.eq_ignore_ascii_case("api-key")
        && bool::from(given.trim().as_bytes().ct_eq(key.as_bytes()))
}

type Ws = tungstenite::WebSocket<Conn>;

/// Sends the error text, closes, and waits (briefly) for the client's close.
fn fail(ws: &mut Ws, peer: &str, code: CloseCode, msg: String) {
    eprintln!("[serve] {peer}: {msg}");
    let _ = ws.send(Message::Text(msg.into()));
    let _ = ws.close(Some(CloseFrame {
        code,
        reason: "bad request; see the previous frame".into(),
    }));
    let _ = ws.flush();
    while ws.read().is_ok() {}
}

fn handle(
    tcp: TcpStream,
    conn: u64,
    jobs: mpsc::Sender<Job>,
    opts: Arc<ServerOptions>,
    metadata: Arc<Vec<u8>>,
) {
    let peer = tcp.peer_addr().map(|a| a.to_string()).unwrap_or_default();
    let mut stream = Conn::new(tcp, opts.handshake_timeout);
    match stream.read_head() {
        Ok(Route::Websocket) => {}
        Ok(Route::Health) => return drop(stream.respond("200 OK", "OK\n")),
        Ok(Route::NotFound) => {
            return drop(stream.respond(
                "404 Not Found",
                "websocket endpoint; GET /healthz for health\n",
            ))
        }
        Ok(Route::Bad(status)) => return drop(stream.respond(status, "bad request head\n")),
        Err(e) => return eprintln!("[serve] {peer}: request head not received: {e}"),
    }
    let key = opts.api_key.clone();
    let auth = move |req: &tungstenite::handshake::server::Request, resp| {
        if let Some(k) = &key {
            if !authorized(
                req.headers()
                    .get("authorization")
                    .and_then(|v| v.to_str().ok()),
                k,
            ) {
                let mut r = tungstenite::handshake::server::ErrorResponse::new(Some(
                    "missing or wrong API key\n".into(),
                ));
                *r.status_mut() = tungstenite::http::StatusCode::UNAUTHORIZED;
                return Err(r);
            }
        }
        Ok(resp)
    };
    let cfg = WebSocketConfig::default()
        .max_message_size(Some(opts.max_message_bytes))
        .max_frame_size(Some(opts.max_message_bytes));
    let mut ws = match tungstenite::accept_hdr_with_config(stream, auth, Some(cfg)) {
        Ok(ws) => ws,
        Err(e) => return eprintln!("[serve] {peer}: handshake refused: {e}"),
    };
    if ws.get_mut().after_handshake(opts.message_timeout).is_err()
        || ws.send(Message::Binary(metadata.to_vec().into())).is_err()
    {
        return;
    }
    serve_client(&mut ws, &peer, conn, &jobs, &opts);
    let _ = jobs.send(Job::Closed { conn });
}

fn serve_client(
    ws: &mut Ws,
    peer: &str,
    conn: u64,
    jobs: &mpsc::Sender<Job>,
    opts: &ServerOptions,
) {
    let mut prev_total: Option<f64> = None;
    loop {
        let msg = ws.read();
        ws.get_mut().message_done();
        let msg = match msg {
            Ok(Message::Binary(b)) => b,
            Ok(Message::Text(t)) => t.as_bytes().to_vec().into(),
            Ok(Message::Close(_))
            | Err(tungstenite::Error::ConnectionClosed)
            | Err(tungstenite::Error::AlreadyClosed) => return,
            Ok(_) => continue,
            Err(tungstenite::Error::Capacity(e)) => {
                fail(
                    ws,
                    peer,
                    CloseCode::Size,
                    format!(
                        "message too large: {e} (limit {} bytes, --max-message-bytes)",
                        opts.max_message_bytes
                    ),
                );
                return ws.get_mut().drain_unread();
            }
            Err(tungstenite::Error::Io(e)) if e.kind() == std::io::ErrorKind::TimedOut => {
                return fail(ws, peer, CloseCode::Policy, format!("message not received whole within {:?} of its first byte (--message-timeout)", opts.message_timeout));
            }
            Err(e) => return eprintln!("[serve] {peer}: {e}"),
        };
        let t0 = Instant::now();
        let req = match request::decode(&msg, opts.max_image_side) {
            Ok(r) => r,
            Err(e) => return fail(ws, peer, CloseCode::Policy, e),
        };
        drop(msg);
        if req.reset {
            let _ = jobs.send(Job::Reset { conn });
            let _ = ws.send(Message::Binary(
                pack(&Value::Map(vec![(
                    Value::from("reset"),
                    Value::Boolean(true),
                )]))
                .into(),
            ));
            eprintln!("[serve] {peer}: reset");
            continue;
        }
        let Some(image) = req.image else {
            return fail(
                ws,
                peer,
                CloseCode::Policy,
                "request has no `observation/image`".into(),
            );
        };
        let Some(prompt) = req.prompt else {
            return fail(
                ws,
                peer,
                CloseCode::Policy,
                "request has no string `prompt`".into(),
            );
        };
        let (tx, rx) = mpsc::channel();
        let (w, h) = (image.width, image.height);
        if jobs
            .send(Job::Infer {
                conn,
                image,
                prompt,
                reply: tx,
            })
            .is_err()
        {
            return;
        }
        match rx.recv() {
            Ok(Ok((actions, infer_ms))) => {
                let mut timing = vec![(Value::from("infer_ms"), Value::from(infer_ms))];
                if let Some(p) = prev_total {
                    timing.push((Value::from("prev_total_ms"), Value::from(p)));
                }
                let reply = Value::Map(vec![
                    (Value::from("actions"), ndarray_f32(&actions)),
                    (Value::from("server_timing"), Value::Map(timing)),
                ]);
                if ws.send(Message::Binary(pack(&reply).into())).is_err() {
                    return;
                }
                let total = t0.elapsed().as_secs_f64() * 1e3;
                eprintln!("[serve] {peer}: {w}x{h} image -> {} actions, infer {infer_ms:.1} ms, total {total:.1} ms", actions.len());
                prev_total = Some(total);
            }
            Ok(Err(e)) => return fail(ws, peer, CloseCode::Policy, e.to_string()),
            Err(_) => return,
        }
    }
}

/// The GPU worker: runs every request in arrival order with the client's own episode.
fn worker(policy: Policy, jobs: mpsc::Receiver<Job>) {
    let mut episodes: HashMap<u64, Episode> = HashMap::new();
    for job in jobs {
        match job {
            Job::Infer {
                conn,
                image,
                prompt,
                reply,
            } => {
                let t0 = Instant::now();
                let r = image
                    .preprocess(&policy.gpt.cfg.preprocess)
                    .and_then(|f| policy.step_in(episodes.entry(conn).or_default(), &f, &prompt));
                let _ = reply.send(r.map(|s| (s.actions, t0.elapsed().as_secs_f64() * 1e3)));
            }
            Job::Reset { conn } | Job::Closed { conn } => {
                episodes.remove(&conn);
            }
        }
    }
}

/// A running server (for tests and embedding): its address and accept thread.
pub struct Running {
    pub addr: SocketAddr,
    pub thread: std::thread::JoinHandle<()>,
}

/// Binds and starts serving in background threads.
pub fn start(policy: Policy, opts: ServerOptions) -> Result<Running> {
    let listener = bind(&opts)?;
    start_on(listener, policy, opts)
}

/// Holds one of the connection slots while it lives.
struct Slot(Arc<AtomicUsize>);

impl Drop for Slot {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Answers a connection over the limit with 503, after reading its head briefly so that the
/// client reads the answer rather than a reset.
fn refuse(tcp: TcpStream, limit: usize) {
    let mut c = Conn::new(tcp, Duration::from_secs(2));
    let _ = c.read_head();
    let _ = c.respond(
        "503 Service Unavailable",
        &format!("too many connections (limit {limit}, --max-connections)\n"),
    );
}

/// Starts serving on a listener from [`bind`].
pub fn start_on(listener: TcpListener, policy: Policy, opts: ServerOptions) -> Result<Running> {
    opts.validate()?;
    let addr = listener
        .local_addr()
        .map_err(|e| Error::input(e.to_string()))?;
    let c = &policy.gpt.cfg;
    let metadata = Value::Map(vec![
        (
            Value::from("model_kind"),
            Value::from(if c.act_pred {
                "moto_gpt_finetuned"
            } else {
                "moto_gpt_pretrained"
            }),
        ),
        (Value::from("action_dim"), Value::from(c.act_dim as u64)),
        (
            Value::from("chunk_size"),
            Value::from(policy.actions_per_call() as u64),
        ),
        (
            Value::from("image_size"),
            Value::from(c.mae.image_size as u64),
        ),
        (
            Value::from("temporal_ensemble"),
            Value::Boolean(policy.opts.temporal_ensemble),
        ),
        (
            Value::from("binary_gripper"),
            Value::Boolean(policy.opts.binary_gripper),
        ),
    ]);
    let metadata = Arc::new(pack(&metadata));
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || worker(policy, rx));
    let opts = Arc::new(opts);
    let next = AtomicU64::new(0);
    let active = Arc::new(AtomicUsize::new(0));
    let refusing = Arc::new(AtomicUsize::new(0));
    let thread = std::thread::spawn(move || {
        // After an accept error (descriptors exhausted, say) the pending connection stays queued:
        // wait before the next try instead of spinning a core on it.
        let mut backoff = Duration::ZERO;
        loop {
            let tcp = match listener.accept() {
                Ok((tcp, _)) => tcp,
                Err(e) => {
                    if backoff.is_zero() {
                        eprintln!("[serve] accept failed: {e}; retrying with back-off");
                    }
                    backoff =
                        (backoff * 2).clamp(Duration::from_millis(10), Duration::from_secs(1));
                    std::thread::sleep(backoff);
                    continue;
                }
            };
            backoff = Duration::ZERO;
            if active.fetch_add(1, Ordering::AcqRel) >= opts.max_connections {
                active.fetch_sub(1, Ordering::AcqRel);
                // The refusals in flight are bounded too: past the limit they are just closed.
                if refusing.fetch_add(1, Ordering::AcqRel) < opts.max_connections {
                    let (slot, limit) = (Slot(refusing.clone()), opts.max_connections);
                    std::thread::spawn(move || {
                        let _slot = slot;
                        refuse(tcp, limit)
                    });
                } else {
                    refusing.fetch_sub(1, Ordering::AcqRel);
                }
                continue;
            }
            let slot = Slot(active.clone());
            let (tx, opts, md) = (tx.clone(), opts.clone(), metadata.clone());
            let conn = next.fetch_add(1, Ordering::Relaxed);
            std::thread::spawn(move || {
                let _slot = slot;
                handle(tcp, conn, tx, opts, md)
            });
        }
    });
    Ok(Running { addr, thread })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn api_key_scheme_matches_in_any_case_and_the_key_exactly() {
        for h in [
            "Api-Key sekrit",
            "api-key sekrit",
            "API-KEY   sekrit ",
            "\tApi-Key\tsekrit",
        ] {
            assert!(authorized(Some(h), "sekrit"), "{h:?}");
        }
        for h in [
            None,
            Some(""),
            Some("Api-Key"),
            Some("Api-Key sekri"),
            Some("Api-Key sekrit2"),
            Some("Bearer sekrit"),
            Some("Api-Keysekrit"),
        ] {
            assert!(!authorized(h, "sekrit"), "{h:?}");
        }
    }

    #[test]
    fn bad_options_are_refused_before_anything_loads() {
        let bad = [
            ServerOptions {
                max_message_bytes: 0,
                ..Default::default()
            },
            ServerOptions {
                max_connections: 0,
                ..Default::default()
            },
            ServerOptions {
                handshake_timeout: Duration::ZERO,
                ..Default::default()
            },
            ServerOptions {
                message_timeout: Duration::ZERO,
                ..Default::default()
            },
            ServerOptions {
                max_image_side: 0,
                ..Default::default()
            },
            ServerOptions {
                api_key: Some(String::new()),
                ..Default::default()
            },
        ];
        for o in bad {
            assert!(o.validate().is_err(), "{o:?}");
        }
        let e = bind(&ServerOptions {
            host: "no such host.invalid".into(),
            port: 0,
            ..Default::default()
        })
        .unwrap_err();
        assert!(e.to_string().contains("--host"), "{e}");
    }
}
