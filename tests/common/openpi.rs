//! The openpi wire format from the client's side, for the server tests: msgpack_numpy ndarrays
//! (keys as bytes), requests, replies.

use moto::image::RgbImage;
use rmpv::Value;
use std::net::{SocketAddr, TcpStream};
use tungstenite::Message;

pub type Ws = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>;

pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

pub fn ndarray(data: Vec<u8>, dtype: &str, shape: &[u64]) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
        ),
    ])
}

/// `{observation/image: uint8 (H, W, 3), prompt}`.
pub fn request(img: &RgbImage, prompt: &str) -> Vec<u8> {
    pack(&Value::Map(vec![
        (
            Value::from("observation/image"),
            ndarray(
                img.data.clone(),
                "|u1",
                &[img.height as u64, img.width as u64, 3],
            ),
        ),
        (Value::from("prompt"), Value::from(prompt)),
    ]))
}

/// A websocket client (with `Authorization: Api-Key KEY` when given) and the metadata frame.
pub fn connect(addr: SocketAddr, key: Option<&str>) -> Result<(Ws, Value), tungstenite::Error> {
    use tungstenite::client::IntoClientRequest;
    let mut req = format!("ws://{addr}").into_client_request().unwrap();
    if let Some(k) = key {
        req.headers_mut()
            .insert("authorization", format!("Api-Key {k}").parse().unwrap());
    }
    let (mut ws, _) = tungstenite::connect(req)?;
    let meta = read_value(&mut ws);
    Ok((ws, meta))
}

/// The next frame, which must be a binary msgpack value.
pub fn read_value(ws: &mut Ws) -> Value {
    match ws.read().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        m => panic!("expected a msgpack frame, got {m:?}"),
    }
}

/// A map's value by key, given as str or bytes.
pub fn key<'a>(m: &'a Value, k: &str) -> &'a Value {
    m.as_map()
        .unwrap()
        .iter()
        .find(|(a, _)| a.as_str() == Some(k) || matches!(a, Value::Binary(b) if b == k.as_bytes()))
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("no key {k}"))
}

/// A reply's actions, flattened, and its number of rows.
pub fn actions(reply: &Value) -> (Vec<f32>, u64) {
    let a = key(reply, "actions");
    assert_eq!(key(a, "dtype").as_str(), Some("<f4"));
    let rows = key(a, "shape").as_array().unwrap()[0].as_u64().unwrap();
    match key(a, "data") {
        Value::Binary(b) => (
            b.chunks(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect(),
            rows,
        ),
        _ => panic!("no data"),
    }
}

/// Decoding bombs: msgpack that claims or holds far more values than any request needs.
pub mod bombs {
    /// An array of `n` nils (msgpack `array32`).
    pub fn nils(n: u32) -> Vec<u8> {
        [&[0xdd][..], &n.to_be_bytes(), &vec![0xc0; n as usize]].concat()
    }

    /// `{key: [nil x n]}`.
    pub fn nils_under(key: &str, n: u32) -> Vec<u8> {
        assert!(key.len() < 32, "a fixstr key");
        [
            &[0x81, 0xa0 | key.len() as u8][..],
            key.as_bytes(),
            &nils(n),
        ]
        .concat()
    }

    /// A map of `n` unknown keys (`k0000000`, ...), each to nil.
    pub fn many_keys(n: u32) -> Vec<u8> {
        let mut out = [&[0xdf][..], &n.to_be_bytes()].concat();
        for i in 0..n {
            out.push(0xa8);
            out.extend_from_slice(format!("k{i:07}").as_bytes());
            out.push(0xc0);
        }
        out
    }
}
