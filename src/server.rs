//! Policy server speaking the openpi websocket + msgpack protocol, so openpi clients work
//! unchanged: on connect the server sends a metadata map; each request is a msgpack map with
//! `observation/image` (uint8 H×W×3 as an openpi ndarray: `{__ndarray__, data, dtype, shape}`)
//! and `prompt`; the reply is `{actions: float32 (chunk, act_dim), server_timing: {infer_ms,
//! prev_total_ms}}`. `{reset: true}` (or a new prompt) starts a new episode. `GET /healthz`
//! answers 200. Requests from all clients go to one GPU worker in arrival order; each client
//! has its own episode state. A bad request gets a text frame saying what is wrong, then the
//! connection closes; other clients are not affected.

use crate::error::{Error, Result};
use crate::image::RgbImage;
use crate::pipelines::policy::{Episode, Policy};
use rmpv::Value;
use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicU64, Ordering};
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
}

impl Default for ServerOptions {
    fn default() -> Self {
        ServerOptions {
            host: "127.0.0.1".into(),
            port: 8000,
            api_key: None,
            max_message_bytes: 32 << 20,
            max_image_side: 4096,
        }
    }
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

/// Reads a key of a msgpack map given as str or bin (openpi packs ndarray keys as bytes).
fn get<'a>(m: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    m.iter()
        .find(|(k, _)| {
            k.as_str() == Some(key) || matches!(k, Value::Binary(b) if b == key.as_bytes())
        })
        .map(|(_, v)| v)
}

fn text(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => s.as_str().map(str::to_string),
        Value::Binary(b) => String::from_utf8(b.clone()).ok(),
        _ => None,
    }
}

/// An openpi ndarray of uint8 (H, W, 3) as an image.
fn image_of(v: &Value, max_side: usize) -> std::result::Result<RgbImage, String> {
    let m = v
        .as_map()
        .ok_or("`observation/image` is not an ndarray map")?;
    if get(m, "__ndarray__").is_none_or(|x| x.as_bool() != Some(true)) {
        return Err("`observation/image` is not an ndarray (no __ndarray__ flag)".into());
    }
    let dtype = get(m, "dtype")
        .and_then(text)
        .ok_or("ndarray without dtype")?;
    if !matches!(dtype.as_str(), "|u1" | "<u1" | "u1" | "uint8") {
        return Err(format!(
            "`observation/image` has dtype {dtype}, expected uint8 (|u1)"
        ));
    }
    let shape: Vec<u64> = get(m, "shape")
        .and_then(Value::as_array)
        .ok_or("ndarray without shape")?
        .iter()
        .map(|d| d.as_u64().ok_or("bad shape entry"))
        .collect::<std::result::Result<_, _>>()?;
    let (h, w) = match shape.as_slice() {
        [h, w, 3] => (*h as usize, *w as usize),
        s => {
            return Err(format!(
                "`observation/image` has shape {s:?}, expected (H, W, 3)"
            ))
        }
    };
    if h == 0 || w == 0 || h > max_side || w > max_side {
        return Err(format!(
            "image {w}x{h} is outside 1..={max_side} pixels per side"
        ));
    }
    let data = match get(m, "data") {
        Some(Value::Binary(b)) => b.clone(),
        _ => return Err("ndarray without binary data".into()),
    };
    if data.len() != h * w * 3 {
        return Err(format!(
            "image data has {} bytes, shape says {}",
            data.len(),
            h * w * 3
        ));
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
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

/// Answers plain HTTP (GET /healthz) without consuming a websocket upgrade request.
fn try_http(stream: &mut TcpStream) -> std::io::Result<bool> {
    let mut buf = [0u8; 2048];
    stream.set_read_timeout(Some(Duration::from_secs(10)))?;
    let n = stream.peek(&mut buf)?;
    let head = String::from_utf8_lossy(&buf[..n]).to_ascii_lowercase();
    if head.contains("upgrade: websocket") {
        return Ok(false);
    }
    let mut sink = vec![0u8; n];
    stream.read_exact(&mut sink)?;
    let (status, body) = if head.starts_with("get /healthz") {
        ("200 OK", "OK\n")
    } else {
        (
            "404 Not Found",
            "websocket endpoint; GET /healthz for health\n",
        )
    };
    write!(stream, "HTTP/1.1 {status}\r\ncontent-type: text/plain\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}", body.len())?;
    Ok(true)
}

fn handle(
    mut stream: TcpStream,
    conn: u64,
    jobs: mpsc::Sender<Job>,
    opts: Arc<ServerOptions>,
    metadata: Arc<Vec<u8>>,
) {
    let peer = stream
        .peer_addr()
        .map(|a| a.to_string())
        .unwrap_or_default();
    if try_http(&mut stream).unwrap_or(true) {
        return;
    }
    let _ = stream.set_read_timeout(None);
    let key = opts.api_key.clone();
    let auth = move |req: &tungstenite::handshake::server::Request, resp| {
        if let Some(k) = &key {
            let ok = req
                .headers()
                .get("authorization")
                .and_then(|v| v.to_str().ok())
                .is_some_and(|v| v == format!("Api-Key {k}"));
            if !ok {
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
        Err(e) => {
            eprintln!("[serve] {peer}: handshake refused: {e}");
            return;
        }
    };
    if ws.send(Message::Binary(metadata.to_vec().into())).is_err() {
        return;
    }
    let fail = |ws: &mut tungstenite::WebSocket<TcpStream>, code: CloseCode, msg: String| {
        eprintln!("[serve] {peer}: {msg}");
        let _ = ws.send(Message::Text(msg.into()));
        let _ = ws.close(Some(CloseFrame {
            code,
            reason: "bad request; see the previous frame".into(),
        }));
        let _ = ws.flush();
        // Drain until the client acknowledges the close.
        while ws.read().is_ok() {}
    };
    let mut prev_total: Option<f64> = None;
    loop {
        let msg = match ws.read() {
            Ok(Message::Binary(b)) => b.to_vec(),
            Ok(Message::Text(t)) => t.as_bytes().to_vec(),
            Ok(Message::Close(_))
            | Err(tungstenite::Error::ConnectionClosed)
            | Err(tungstenite::Error::AlreadyClosed) => break,
            Ok(_) => continue,
            Err(tungstenite::Error::Capacity(e)) => {
                fail(
                    &mut ws,
                    CloseCode::Size,
                    format!(
                        "message too large: {e} (limit {} bytes, --max-message-bytes)",
                        opts.max_message_bytes
                    ),
                );
                drain_unread(ws.get_mut());
                break;
            }
            Err(e) => {
                eprintln!("[serve] {peer}: {e}");
                break;
            }
        };
        let t0 = Instant::now();
        let value = match rmpv::decode::read_value(&mut &msg[..]) {
            Ok(v) => v,
            Err(e) => {
                fail(
                    &mut ws,
                    CloseCode::Unsupported,
                    format!("request is not msgpack: {e}"),
                );
                break;
            }
        };
        let Some(map) = value.as_map() else {
            fail(
                &mut ws,
                CloseCode::Unsupported,
                "request is not a msgpack map".into(),
            );
            break;
        };
        if get(map, "reset").and_then(Value::as_bool) == Some(true) {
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
        let image = match get(map, "observation/image").or_else(|| get(map, "image")) {
            Some(v) => image_of(v, opts.max_image_side),
            None => Err("request has no `observation/image`".into()),
        };
        let image = match image {
            Ok(i) => i,
            Err(e) => {
                fail(&mut ws, CloseCode::Policy, e);
                break;
            }
        };
        let Some(prompt) = get(map, "prompt").and_then(text) else {
            fail(
                &mut ws,
                CloseCode::Policy,
                "request has no string `prompt`".into(),
            );
            break;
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
            break;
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
                    break;
                }
                let total = t0.elapsed().as_secs_f64() * 1e3;
                eprintln!("[serve] {peer}: {w}x{h} image -> {} actions, infer {infer_ms:.1} ms, total {total:.1} ms", actions.len());
                prev_total = Some(total);
            }
            Ok(Err(e)) => {
                fail(&mut ws, CloseCode::Policy, e.to_string());
                break;
            }
            Err(_) => break,
        }
    }
    let _ = jobs.send(Job::Closed { conn });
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
            Job::Reset { conn } => {
                episodes.remove(&conn);
            }
            Job::Closed { conn } => {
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
    let listener = TcpListener::bind((opts.host.as_str(), opts.port))
        .map_err(|e| Error::input(format!("cannot listen on {}:{}: {e}", opts.host, opts.port)))?;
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
            Value::from(policy.chunk() as u64),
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
    let next = Arc::new(AtomicU64::new(0));
    let thread = std::thread::spawn(move || {
        for stream in listener.incoming().flatten() {
            let (tx, opts, md) = (tx.clone(), opts.clone(), metadata.clone());
            let conn = next.fetch_add(1, Ordering::Relaxed);
            std::thread::spawn(move || handle(stream, conn, tx, opts, md));
        }
    });
    Ok(Running { addr, thread })
}

/// Reads and discards what the client is still sending (the rest of an oversized message) for
/// up to 5 s, so closing the socket does not reset the connection before the client has read
/// the error frame (closing with unread data makes the kernel send a reset).
fn drain_unread(stream: &mut TcpStream) {
    use std::io::Read;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
    let _ = stream.set_read_timeout(Some(std::time::Duration::from_millis(200)));
    let mut buf = vec![0u8; 64 << 10];
    while std::time::Instant::now() < deadline {
        match stream.read(&mut buf) {
            Ok(0) => break,
            Ok(_) => continue,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                        | std::io::ErrorKind::Interrupted
                ) =>
            {
                continue
            }
            Err(_) => break,
        }
    }
}
