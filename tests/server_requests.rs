//! The server's request decoder on its own: what a request may allocate, measured by a counting
//! allocator on the decoding thread, for valid requests, decoding bombs, the committed corpus and
//! a seeded mutation loop (the fuzz target's work, in `cargo test`).

mod common;
use common::openpi::bombs;
use moto::server::request::decode;
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static LIVE: Cell<usize> = const { Cell::new(0) };
    static PEAK: Cell<usize> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; the bookkeeping touches only const-initialised
// thread-locals without destructors, which never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            let live = LIVE.with(|c| {
                c.set(c.get() + l.size());
                c.get()
            });
            PEAK.with(|p| p.set(p.get().max(live)));
        }
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        if COUNTING.with(Cell::get) {
            LIVE.with(|c| c.set(c.get().saturating_sub(l.size())));
        }
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Decodes `msg` and returns the result with the peak bytes the decoding allocated.
fn measured(msg: &[u8]) -> (Result<moto::server::request::Request, String>, usize) {
    LIVE.with(|c| c.set(0));
    PEAK.with(|c| c.set(0));
    COUNTING.with(|c| c.set(true));
    let r = decode(msg, 4096);
    COUNTING.with(|c| c.set(false));
    (r, PEAK.with(Cell::get))
}

/// What a request may allocate: its image and prompt (copied out of the message once), and
/// a few kilobytes (an error's text, a shape).
fn bound(r: &Result<moto::server::request::Request, String>) -> usize {
    let image = r
        .as_ref()
        .ok()
        .and_then(|r| r.image.as_ref())
        .map_or(0, |i| i.data.len());
    let prompt = r
        .as_ref()
        .ok()
        .and_then(|r| r.prompt.as_ref())
        .map_or(0, String::len);
    image + prompt + 4096
}

fn check(msg: &[u8], what: &str) -> Result<moto::server::request::Request, String> {
    let (r, peak) = measured(msg);
    assert!(
        peak <= bound(&r),
        "{what}: {peak} bytes allocated for a {}-byte message ({r:?})",
        msg.len()
    );
    if let Ok(req) = &r {
        if let Some(i) = &req.image {
            assert_eq!(i.data.len(), i.width * i.height * 3, "{what}");
        }
    }
    r
}

fn ndarray(data: &[u8], h: u32, w: u32) -> Vec<u8> {
    let mut v = vec![0x84, 0xc4, 11];
    v.extend_from_slice(b"__ndarray__");
    v.push(0xc3);
    v.extend_from_slice(&[0xc4, 4]);
    v.extend_from_slice(b"data");
    v.push(0xc6);
    v.extend_from_slice(&(data.len() as u32).to_be_bytes());
    v.extend_from_slice(data);
    v.extend_from_slice(&[0xc4, 5]);
    v.extend_from_slice(b"dtype");
    v.extend_from_slice(&[0xa3, b'|', b'u', b'1']);
    v.extend_from_slice(&[0xc4, 5]);
    v.extend_from_slice(b"shape");
    v.extend_from_slice(&[0x93, 0xce]);
    v.extend_from_slice(&h.to_be_bytes());
    v.push(0xce);
    v.extend_from_slice(&w.to_be_bytes());
    v.push(3);
    v
}

fn request(data: &[u8], h: u32, w: u32, extra: &[u8]) -> Vec<u8> {
    let mut v = vec![0x83, 0xb1];
    v.extend_from_slice(b"observation/image");
    v.extend(ndarray(data, h, w));
    v.extend_from_slice(&[0xa6]);
    v.extend_from_slice(b"prompt");
    v.extend_from_slice(&[0xa5]);
    v.extend_from_slice(b"go on");
    v.extend_from_slice(&[0xa5]);
    v.extend_from_slice(b"extra");
    v.extend_from_slice(extra);
    v
}

#[test]
fn a_request_allocates_its_image_and_little_else() {
    let img: Vec<u8> = (0..200 * 160 * 3).map(|i| (i * 7) as u8).collect();
    let r = check(&request(&img, 160, 200, &[0xc0]), "valid").unwrap();
    assert_eq!(r.image.unwrap().data, img);
    // Megabytes of skipped extras cost nothing.
    let extras = [
        &[0xdd][..],
        &(1u32 << 22).to_be_bytes(),
        &vec![0x90; 1 << 22],
    ]
    .concat();
    assert!(check(&request(&img, 160, 200, &extras), "with extras").is_ok());
}

#[test]
fn decoding_bombs_allocate_nothing() {
    let n: u32 = 30 << 20;
    assert!(check(&bombs::nils(n), "30M nils")
        .unwrap_err()
        .contains("not a msgpack map"));
    assert!(check(&bombs::nils_under("prompt", n), "prompt of 30M nils").is_err());
    assert!(check(
        &bombs::nils_under("state", n),
        "30M nils under an unknown key"
    )
    .unwrap()
    .image
    .is_none());
    let deep = [&[0x81, 0xa5][..], b"state", &vec![0x91; 1 << 20], &[0xc0]].concat();
    assert!(check(&deep, "a million nested arrays").is_ok());
    assert!(check(&bombs::many_keys(1 << 20), "a million keys").is_ok());
    // A shape of 4096 x 4096 over 12 bytes: refused before 48 MiB are allocated.
    assert!(
        check(&request(&[0; 12], 4096, 4096, &[0xc0]), "lying shape")
            .unwrap_err()
            .contains("bytes")
    );
}

#[test]
fn the_committed_corpus_decodes_as_named() {
    let dir = common::fixtures().join("server-requests");
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "msgpack") {
            continue;
        }
        let name = p.file_name().unwrap().to_string_lossy().to_string();
        let r = check(&std::fs::read(&p).unwrap(), &name);
        assert_eq!(r.is_ok(), name.starts_with("ok-"), "{name}: {r:?}");
        n += 1;
    }
    assert!(n >= 10, "corpus has {n} files");
}

#[test]
fn mutated_requests_never_panic_or_allocate_past_their_bound() {
    let dir = common::fixtures().join("server-requests");
    let seeds: Vec<Vec<u8>> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "msgpack"))
        .map(|p| std::fs::read(p).unwrap())
        .collect();
    let markers = [
        0xc0, 0xc4, 0xc5, 0xc6, 0xc7, 0xc9, 0xd4, 0xd8, 0xd9, 0xdb, 0xdc, 0xdd, 0xde, 0xdf, 0xff,
        0x00, 0x9f, 0x8f, 0xbf, 0xca, 0xcb, 0xcf, 0xd3,
    ];
    let mut rng = SmallRng::seed_from_u64(40);
    let (mut ok, mut err) = (0, 0);
    for _ in 0..20_000 {
        let mut m = seeds[rng.gen_range(0..seeds.len())].clone();
        for _ in 0..rng.gen_range(1..4) {
            let at = rng.gen_range(0..m.len().max(1));
            match rng.gen_range(0..5) {
                0 if !m.is_empty() => m[at] ^= 1 << rng.gen_range(0..8),
                1 if !m.is_empty() => m[at] = markers[rng.gen_range(0..markers.len())],
                2 => m.insert(at.min(m.len()), rng.gen()),
                3 if !m.is_empty() => {
                    let end = (at + rng.gen_range(1..16)).min(m.len());
                    m.drain(at..end);
                }
                _ => m.truncate(at),
            }
        }
        match check(&m, "mutated") {
            Ok(_) => ok += 1,
            Err(_) => err += 1,
        }
    }
    assert!(
        ok > 100 && err > 100,
        "mutations decoded {ok} and were refused {err} times"
    );
}
