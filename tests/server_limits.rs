//! The policy server against hostile and careless clients on 127.0.0.1: request heads split or
//! long, stalled handshakes and messages, too many connections, decoding bombs. Each is bounded
//! in time here (short deadlines) and the server keeps serving.

mod common;
use common::openpi::{self, Ws};
use common::*;
use moto::image::RgbImage;
use moto::models::moto_gpt::MotoGpt;
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::server::{start, ServerOptions};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use tungstenite::Message;

/// The test server's deadlines: short, yet far above what a loaded 2-core machine takes to
/// answer a request head written in two parts.
const TIMEOUT: Duration = Duration::from_secs(2);
const MAX_CONNECTIONS: usize = 4;

/// One server for the whole binary, with short deadlines and a small connection limit.
fn server() -> SocketAddr {
    static ADDR: OnceLock<SocketAddr> = OnceLock::new();
    *ADDR.get_or_init(|| {
        let policy = Policy::new(
            MotoGpt::load(&gpu(), &converted("moto_gpt_finetuned_calvin")).unwrap(),
            PolicyOptions::default(),
        )
        .unwrap();
        let opts = ServerOptions {
            port: 0,
            handshake_timeout: TIMEOUT,
            message_timeout: TIMEOUT,
            max_connections: MAX_CONNECTIONS,
            max_message_bytes: 40 << 20,
            ..Default::default()
        };
        start(policy, opts).unwrap().addr
    })
}

/// Tests that open connections run one at a time, so the connection limit is theirs alone.
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static M: std::sync::Mutex<()> = std::sync::Mutex::new(());
    M.lock().unwrap_or_else(|p| p.into_inner())
}

fn handshake(path: &str, extra: &str) -> String {
    format!("GET {path} HTTP/1.1\r\nHost: x\r\n{extra}Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n")
}

/// Sends `parts` with a pause between them and returns the status line of the answer.
fn status_after(parts: &[&str], pause: Duration) -> String {
    let mut s = TcpStream::connect(server()).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    for (i, p) in parts.iter().enumerate() {
        if i > 0 {
            std::thread::sleep(pause);
        }
        s.write_all(p.as_bytes()).unwrap();
    }
    // Up to the end of the status line, however the answer is split into segments.
    let mut got = Vec::new();
    let mut buf = [0u8; 512];
    while !got.windows(2).any(|w| w == b"\r\n") {
        match s.read(&mut buf) {
            Ok(0) | Err(_) => break,
            Ok(n) => got.extend_from_slice(&buf[..n]),
        }
    }
    String::from_utf8_lossy(&got)
        .lines()
        .next()
        .unwrap_or("")
        .to_string()
}

#[test]
fn request_heads_are_parsed_not_peeked() {
    let _g = serial();
    let ws = handshake("/", "Upgrade: websocket\r\n");
    let (line, rest) = ws.split_once("\r\n").unwrap();
    // Split over two writes, the headers 0.3 s after the request line.
    assert!(
        status_after(&[&format!("{line}\r\n"), rest], Duration::from_millis(300)).contains("101")
    );
    // Over 2 KB of headers before Upgrade.
    let pad = format!("X-Pad: {}\r\n", "a".repeat(4000));
    assert!(status_after(
        &[&handshake("/", &format!("{pad}Upgrade: websocket\r\n"))],
        Duration::ZERO
    )
    .contains("101"));
    // No space after the colon, another case.
    assert!(
        status_after(&[&handshake("/", "Upgrade:WebSocket\r\n")], Duration::ZERO).contains("101")
    );
    // Health by path, split too; anything else 404; a head over the limit 431.
    assert!(status_after(
        &["GET /heal", "thz HTTP/1.1\r\nHost: x\r\n\r\n"],
        Duration::from_millis(300)
    )
    .contains("200"));
    assert!(status_after(&["GET /other HTTP/1.1\r\n\r\n"], Duration::ZERO).contains("404"));
    assert!(status_after(
        &[&format!(
            "GET / HTTP/1.1\r\nX-Pad: {}\r\n\r\n",
            "a".repeat(20000)
        )],
        Duration::ZERO
    )
    .contains("431"));
}

/// Seconds until the server closes `s` (reads until EOF or a reset).
fn closed_after(mut s: TcpStream) -> f64 {
    let t = Instant::now();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut buf = [0u8; 4096];
    while let Ok(n) = s.read(&mut buf) {
        if n == 0 {
            break;
        }
    }
    t.elapsed().as_secs_f64()
}

#[test]
fn stalled_handshakes_and_messages_are_closed_at_their_deadline() {
    let _g = serial();
    let limit = TIMEOUT.as_secs_f64() + 3.0;
    // Nothing sent at all.
    assert!(closed_after(TcpStream::connect(server()).unwrap()) < limit);
    // A partial head.
    let mut s = TcpStream::connect(server()).unwrap();
    s.write_all(b"GET / HTTP/1.1\r\nHost: x\r\n").unwrap();
    assert!(closed_after(s) < limit);
    // A slow one: a byte every 200 ms never completes within the deadline.
    let mut s = TcpStream::connect(server()).unwrap();
    let t = Instant::now();
    let head = handshake("/", "Upgrade: websocket\r\n");
    for b in head.bytes() {
        if s.write_all(&[b]).is_err() || t.elapsed().as_secs_f64() > limit {
            break;
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    assert!(
        t.elapsed().as_secs_f64() < limit,
        "a byte-by-byte handshake was held for {:.1} s",
        t.elapsed().as_secs_f64()
    );
    // After the handshake: a message begun and never finished is closed with a reason.
    let (mut ws, _) = tungstenite::connect(format!("ws://{}", server())).unwrap();
    let _meta = ws.read().unwrap();
    let tcp = match ws.get_mut() {
        tungstenite::stream::MaybeTlsStream::Plain(t) => t,
        _ => unreachable!(),
    };
    // A masked binary frame announcing 1000 bytes, 10 of them sent.
    tcp.write_all(&[0x82, 0x80 | 126, 0x03, 0xe8, 1, 2, 3, 4])
        .unwrap();
    tcp.write_all(&[0; 10]).unwrap();
    let t = Instant::now();
    match ws.read() {
        Ok(Message::Text(m)) => assert!(m.contains("--message-timeout"), "{m}"),
        other => panic!("expected the deadline's error frame, got {other:?}"),
    }
    assert!(t.elapsed().as_secs_f64() < limit);
}

fn request(img: &RgbImage) -> Vec<u8> {
    openpi::request(img, INSTR)
}

fn frame() -> RgbImage {
    RgbImage::load(&fixtures().join(format!("inputs/{CLIP}_f000.png"))).unwrap()
}

fn reply_rows(ws: &mut Ws) -> u64 {
    openpi::actions(&openpi::read_value(ws)).1
}

#[test]
fn an_idle_client_keeps_its_connection_and_the_reply_has_the_metadata_chunk() {
    let _g = serial();
    let (mut ws, meta) = tungstenite::connect(format!("ws://{}", server())).unwrap();
    let meta = match meta.status().as_u16() {
        101 => match ws.read().unwrap() {
            Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
            m => panic!("{m:?}"),
        },
        s => panic!("status {s}"),
    };
    let chunk = meta
        .as_map()
        .unwrap()
        .iter()
        .find(|(k, _)| k.as_str() == Some("chunk_size"))
        .unwrap()
        .1
        .as_u64()
        .unwrap();
    // Idle past the message deadline: it counts from a message's first byte only.
    std::thread::sleep(TIMEOUT * 2);
    ws.send(Message::Binary(request(&frame()).into())).unwrap();
    // No --chunk: sequence_length x chunk_size of the model's config.
    let cfg = moto::config::Converted::load(&converted("moto_gpt_finetuned_calvin")).unwrap();
    let moto::config::Model::MotoGpt(c) = cfg.model else {
        panic!()
    };
    assert_eq!(chunk, (c.sequence_length * c.chunk_size) as u64);
    assert_eq!(reply_rows(&mut ws), chunk);
}

#[test]
fn connections_over_the_limit_get_503_and_a_freed_slot_serves_again() {
    let _g = serial();
    // Let connections of earlier tests finish closing.
    std::thread::sleep(Duration::from_millis(300));
    let held: Vec<Ws> = (0..MAX_CONNECTIONS)
        .map(|_| {
            tungstenite::connect(format!("ws://{}", server()))
                .unwrap()
                .0
        })
        .collect();
    match tungstenite::connect(format!("ws://{}", server())) {
        Err(tungstenite::Error::Http(r)) => {
            assert_eq!(r.status().as_u16(), 503);
            let body = String::from_utf8_lossy(r.body().as_deref().unwrap_or_default()).to_string();
            assert!(body.contains("--max-connections"), "{body}");
        }
        other => panic!("expected 503, got {:?}", other.map(|_| ())),
    }
    drop(held);
    let t = Instant::now();
    loop {
        match tungstenite::connect(format!("ws://{}", server())) {
            Ok((mut ws, _)) => {
                let _meta = ws.read().unwrap();
                ws.send(Message::Binary(request(&frame()).into())).unwrap();
                assert!(reply_rows(&mut ws) > 0);
                break;
            }
            Err(_) if t.elapsed() < Duration::from_secs(10) => {
                std::thread::sleep(Duration::from_millis(100))
            }
            Err(e) => panic!("slots were not freed: {e}"),
        }
    }
}

/// Decoding bombs get an error frame (not a gigabyte of allocations), and the server goes on.
#[test]
fn decoding_bombs_are_refused_with_an_error() {
    let _g = serial();
    let n: u32 = 30 << 20;
    let (nils, nested) = (
        openpi::bombs::nils(n),
        openpi::bombs::nils_under("prompt", n),
    );
    // Three million unknown keys, skipped without allocating; then nothing to run.
    let many = openpi::bombs::many_keys(3 << 20);
    for (bomb, needle) in [
        (nils, "not a msgpack map"),
        (nested, "`prompt` is not a string"),
        (many, "no `observation/image`"),
    ] {
        let (mut ws, _) = tungstenite::connect(format!("ws://{}", server())).unwrap();
        let _meta = ws.read().unwrap();
        ws.send(Message::Binary(bomb.into())).unwrap();
        match ws.read() {
            Ok(Message::Text(t)) => assert!(t.contains(needle), "`{t}` should mention `{needle}`"),
            other => panic!("expected an error frame, got {other:?}"),
        }
    }
    let (mut ws, _) = tungstenite::connect(format!("ws://{}", server())).unwrap();
    let _meta = ws.read().unwrap();
    ws.send(Message::Binary(request(&frame()).into())).unwrap();
    assert!(reply_rows(&mut ws) > 0);
}
