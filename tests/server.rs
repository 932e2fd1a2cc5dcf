//! The policy server on 127.0.0.1: concurrent clients with their own episodes get the same
//! actions as the library, bad requests get an error and a clean close, others keep working.

mod common;
use common::openpi::{connect, key, ndarray, request, Ws};
use common::*;
use moto::image::RgbImage;
use moto::models::moto_gpt::MotoGpt;
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::server::{start, ServerOptions};
use rmpv::Value;
use std::io::{Read, Write};
use std::net::TcpStream;
use tungstenite::Message;

const INSTR: &str = "pick up the red block";

fn opts() -> PolicyOptions {
    PolicyOptions {
        chunk: Some(8),
        mlmp: 1,
        binary_gripper: true,
        temporal_ensemble: true,
        kv_cache: true,
    }
}

fn image(f: &str) -> RgbImage {
    RgbImage::load(&fixtures().join(format!("inputs/calvin_2786_2850_{f}.png"))).unwrap()
}

fn actions(reply: &Value) -> Vec<f32> {
    openpi::actions(reply).0
}

fn infer(ws: &mut Ws, img: &RgbImage, prompt: &str) -> Value {
    ws.send(Message::Binary(request(img, prompt).into()))
        .unwrap();
    match ws.read().unwrap() {
        Message::Binary(b) => rmpv::decode::read_value(&mut &b[..]).unwrap(),
        m => panic!("reply was {m:?}"),
    }
}

#[test]
fn concurrent_clients_match_the_library_and_bad_requests_are_refused() {
    let dir = converted("moto_gpt_finetuned_calvin");
    let policy = Policy::new(MotoGpt::load(&gpu(), &dir).unwrap(), opts()).unwrap();
    let server = start(
        policy,
        ServerOptions {
            port: 0,
            api_key: Some("sekrit".into()),
            max_message_bytes: 1 << 20,
            ..Default::default()
        },
    )
    .unwrap();
    let addr = server.addr;

    // Reference actions from the library: an episode over three frames.
    let mut lib = Policy::new(MotoGpt::load(&gpu(), &dir).unwrap(), opts()).unwrap();
    let m = &lib.gpt;
    let frames = ["f000", "f005", "f010"];
    let pre: Vec<Vec<f32>> = frames
        .iter()
        .map(|f| image(f).preprocess(&m.cfg.preprocess).unwrap())
        .collect();
    let want: Vec<Vec<f32>> = pre
        .iter()
        .map(|f| lib.step(f, INSTR).unwrap().actions.concat())
        .collect();

    // Health check.
    let mut s = TcpStream::connect(addr).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n")
        .unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).unwrap();
    assert!(resp.starts_with("HTTP/1.1 200"), "{resp}");

    // Several clients at once, two episodes each (reset between them): per-client ensembles.
    let clients: Vec<_> = (0..3)
        .map(|c| {
            let want = want.clone();
            std::thread::spawn(move || {
                let (mut ws, meta) = connect(addr, Some("sekrit")).unwrap();
                assert_eq!(key(&meta, "action_dim").as_u64(), Some(7));
                // With the temporal ensemble a reply holds one action: the rows a client's
                // action horizon must be.
                assert_eq!(key(&meta, "chunk_size").as_u64(), Some(1));
                for episode in 0..2 {
                    for (k, f) in frames.iter().enumerate() {
                        let r = infer(&mut ws, &image(f), INSTR);
                        let got = actions(&r);
                        let err = max_rel_err(&got, &want[k]);
                        assert!(
                            err < 1e-5,
                            "client {c} episode {episode} step {k}: {got:?} vs {:?}",
                            want[k]
                        );
                        assert!(key(&r, "server_timing").as_map().is_some());
                    }
                    let mut out = Vec::new();
                    rmpv::encode::write_value(
                        &mut out,
                        &Value::Map(vec![(Value::from("reset"), Value::Boolean(true))]),
                    )
                    .unwrap();
                    ws.send(Message::Binary(out.into())).unwrap();
                    let _ = ws.read().unwrap();
                }
            })
        })
        .collect();
    for c in clients {
        c.join().unwrap();
    }

    // Refused without the API key.
    assert!(connect(addr, None).is_err());
    assert!(connect(addr, Some("wrong")).is_err());

    // Every kind of bad request: an error text frame, then a close; the server keeps serving.
    let img = image("f000");
    let bad = |payload: Vec<u8>, needle: &str| {
        let (mut ws, _) = connect(addr, Some("sekrit")).unwrap();
        ws.send(Message::Binary(payload.into())).unwrap();
        match ws.read() {
            Ok(Message::Text(t)) => {
                assert!(t.contains(needle), "error `{t}` should mention `{needle}`")
            }
            other => panic!("expected an error frame mentioning {needle}, got {other:?}"),
        }
        loop {
            match ws.read() {
                Ok(Message::Close(_)) | Err(_) => break,
                Ok(_) => {}
            }
        }
    };
    let pack = |v: Value| {
        let mut out = Vec::new();
        rmpv::encode::write_value(&mut out, &v).unwrap();
        out
    };
    bad(b"\x85\xa3ab".to_vec(), "not msgpack");
    bad(pack(Value::from(3)), "not a msgpack map");
    bad(
        pack(Value::Map(vec![(
            Value::from("prompt"),
            Value::from(INSTR),
        )])),
        "observation/image",
    );
    bad(
        pack(Value::Map(vec![(
            Value::from("observation/image"),
            ndarray(
                img.data.clone(),
                "|u1",
                &[img.height as u64, img.width as u64, 3],
            ),
        )])),
        "prompt",
    );
    bad(
        pack(Value::Map(vec![
            (
                Value::from("observation/image"),
                ndarray(vec![0; 16], "<f4", &[2, 2, 1]),
            ),
            (Value::from("prompt"), Value::from(INSTR)),
        ])),
        "dtype <f4",
    );
    bad(
        pack(Value::Map(vec![
            (
                Value::from("observation/image"),
                ndarray(vec![0; 12], "|u1", &[2, 2]),
            ),
            (Value::from("prompt"), Value::from(INSTR)),
        ])),
        "shape",
    );
    bad(
        pack(Value::Map(vec![
            (
                Value::from("observation/image"),
                ndarray(vec![0; 5000 * 3], "|u1", &[5000, 1, 3]),
            ),
            (Value::from("prompt"), Value::from(INSTR)),
        ])),
        "outside",
    );
    bad(
        pack(Value::Map(vec![
            (
                Value::from("observation/image"),
                ndarray(vec![0; 10], "|u1", &[2, 2, 3]),
            ),
            (Value::from("prompt"), Value::from(INSTR)),
        ])),
        "bytes",
    );
    bad(request(&img, ""), "empty");
    let big = RgbImage {
        width: 700,
        height: 700,
        data: vec![7; 700 * 700 * 3],
    };
    bad(request(&big, INSTR), "too large");

    // Still serving.
    let (mut ws, _) = connect(addr, Some("sekrit")).unwrap();
    let r = infer(&mut ws, &image("f000"), INSTR);
    assert!(max_rel_err(&actions(&r), &want[0]) < 1e-5);
}
