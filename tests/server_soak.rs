//! `moto serve` as a child process on 127.0.0.1, measured from outside: a bounded soak of
//! concurrent clients with bad requests mixed in (its RSS before and after, every good reply
//! equal to the library's), and the accept loop with its descriptors exhausted.

mod common;
use common::openpi::{self, pack, Ws};
use common::*;
use moto::image::RgbImage;
use moto::models::moto_gpt::MotoGpt;
use moto::pipelines::policy::{Policy, PolicyOptions};
use rmpv::Value;
use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use tungstenite::Message;

/// A `moto serve` child, killed when dropped.
struct Server {
    child: Child,
    addr: SocketAddr,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(model: &Path, args: &[&str], max_files: Option<u64>) -> Server {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_moto"));
    cmd.args(["serve", "--model", model.to_str().unwrap(), "--port", "0"])
        .args(args);
    cmd.env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .stdout(Stdio::piped())
        .stderr(Stdio::null());
    if let Some(n) = max_files {
        use std::os::unix::process::CommandExt;
        // SAFETY: setrlimit is async-signal-safe; nothing else runs between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                let l = libc::rlimit {
                    rlim_cur: n,
                    rlim_max: n,
                };
                if libc::setrlimit(libc::RLIMIT_NOFILE, &l) != 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
    }
    let mut child = cmd.spawn().unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .split("ws://")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .unwrap_or_else(|| panic!("no address in `{line}`"))
        .parse()
        .unwrap();
    Server { child, addr }
}

/// A /proc/PID/status field in kB.
fn status_kb(pid: u32, field: &str) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    s.lines()
        .find(|l| l.starts_with(field))
        .and_then(|l| l.split_whitespace().nth(1))
        .unwrap()
        .parse()
        .unwrap()
}

/// User + system CPU seconds of a process.
fn cpu_seconds(pid: u32) -> f64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let fields: Vec<&str> = s.rsplit_once(')').unwrap().1.split_whitespace().collect();
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    (fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap()) / ticks
}

fn request(img: &RgbImage) -> Vec<u8> {
    openpi::request(img, INSTR)
}

fn ndarray(data: Vec<u8>, shape: &[u64]) -> Value {
    openpi::ndarray(data, "|u1", shape)
}

/// Bad requests of every kind the soak mixes in; each closes its connection with an error.
fn bad_requests(img: &RgbImage) -> Vec<Vec<u8>> {
    vec![
        b"\x85\xa3ab".to_vec(),
        openpi::bombs::nils(1 << 20),
        pack(&Value::Map(vec![
            (
                Value::from("observation/image"),
                ndarray(vec![0; 12], &[4096, 4096, 3]),
            ),
            (Value::from("prompt"), Value::from(INSTR)),
        ])),
        pack(&Value::Map(vec![(
            Value::from("observation/image"),
            ndarray(img.data.clone(), &[img.height as u64, img.width as u64, 3]),
        )])),
    ]
}

fn connect(addr: SocketAddr) -> Ws {
    openpi::connect(addr, None).unwrap().0
}

fn actions(ws: &mut Ws) -> Vec<f32> {
    openpi::actions(&openpi::read_value(ws)).0
}

const CLIENTS: usize = 8;
const REQUESTS: usize = 200;
/// What the server may grow by over the soak: allocator slack and thread stacks, not a leak of
/// the requests' megabytes (the soak sends over 1 GB in all).
const RSS_GROWTH_KB: u64 = 48 << 10;

#[test]
fn a_soak_of_concurrent_clients_with_bad_requests_keeps_replies_exact_and_memory_flat() {
    let dir = converted("moto_gpt_finetuned_calvin");
    let img = RgbImage::load(&fixtures().join(format!("inputs/{CLIP}_f005.png"))).unwrap();
    let mut lib = Policy::new(
        MotoGpt::load(&gpu(), &dir).unwrap(),
        PolicyOptions::default(),
    )
    .unwrap();
    let want = lib
        .step(&img.preprocess(&lib.gpt.cfg.preprocess).unwrap(), INSTR)
        .unwrap()
        .actions
        .concat();
    let server = serve(&dir, &[], None);
    let addr = server.addr;
    // Warm: every client's first request once, so allocator pools and thread stacks exist.
    let mut ws = connect(addr);
    ws.send(Message::Binary(request(&img).into())).unwrap();
    assert_eq!(actions(&mut ws), want);
    drop(ws);
    let before = status_kb(server.child.id(), "VmRSS:");
    let t = Instant::now();
    let clients: Vec<_> = (0..CLIENTS)
        .map(|c| {
            let (img, want) = (img.clone(), want.clone());
            std::thread::spawn(move || {
                let (good, bad) = (request(&img), bad_requests(&img));
                let mut ws = connect(addr);
                let mut served = 0;
                for r in 0..REQUESTS {
                    if (r + c) % 20 == 19 {
                        ws.send(Message::Binary(
                            bad[(r / 20 + c) % bad.len()].clone().into(),
                        ))
                        .unwrap();
                        assert!(
                            matches!(ws.read(), Ok(Message::Text(_))),
                            "client {c} request {r}: no error frame"
                        );
                        while ws.read().is_ok() {}
                        ws = connect(addr);
                        continue;
                    }
                    ws.send(Message::Binary(good.clone().into())).unwrap();
                    assert_eq!(actions(&mut ws), want, "client {c} request {r}");
                    served += 1;
                }
                served
            })
        })
        .collect();
    let served: usize = clients.into_iter().map(|c| c.join().unwrap()).sum();
    let after = status_kb(server.child.id(), "VmRSS:");
    eprintln!(
        "{served} good replies in {:.1} s; server RSS {before} kB before, {after} kB after",
        t.elapsed().as_secs_f64()
    );
    assert_eq!(served, CLIENTS * REQUESTS - CLIENTS * REQUESTS / 20);
    assert!(
        after <= before + RSS_GROWTH_KB,
        "server RSS grew from {before} kB to {after} kB"
    );
}

fn healthz(addr: SocketAddr) -> Option<String> {
    let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(2))).ok()?;
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        .ok()?;
    let mut r = String::new();
    s.read_to_string(&mut r).ok()?;
    Some(r)
}

/// Descriptors exhausted by half-open connections: the accept loop backs off instead of
/// spinning a core, the handshake deadline frees the descriptors, and health answers again.
#[test]
fn exhausted_descriptors_neither_spin_nor_stop_the_server() {
    let dir = converted("moto_gpt_finetuned_calvin");
    let server = serve(&dir, &["--handshake-timeout", "2"], Some(64));
    let pid = server.child.id();
    let open = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .count();
    assert!(open < 60, "the server holds {open} descriptors at rest");
    let half_open: Vec<TcpStream> = (0..80)
        .filter_map(|_| TcpStream::connect_timeout(&server.addr, Duration::from_secs(1)).ok())
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    let cpu0 = cpu_seconds(pid);
    std::thread::sleep(Duration::from_secs(1));
    let busy = cpu_seconds(pid) - cpu0;
    assert!(
        busy < 0.5,
        "the server used {busy:.2} s of CPU in 1 s with its descriptors exhausted"
    );
    let t = Instant::now();
    let answer = loop {
        match healthz(server.addr) {
            Some(r) if r.starts_with("HTTP/1.1 200") => break r,
            _ if t.elapsed() < Duration::from_secs(20) => {
                std::thread::sleep(Duration::from_millis(200))
            }
            other => panic!("no health answer within 20 s: {other:?}"),
        }
    };
    assert!(answer.ends_with("OK\n"));
    drop(half_open);
}
