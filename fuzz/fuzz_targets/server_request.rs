//! Fuzzes the policy server's request decoder: any message must give Ok or Err, never a panic,
//! a hang or an allocation beyond the message and its one image. Seeds:
//! `cargo fuzz run server_request ../tests/fixtures/server-requests` (nightly) from this folder.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(r) = moto::server::request::decode(data, 4096) {
        if let Some(img) = r.image {
            assert_eq!(img.data.len(), img.width * img.height * 3);
        }
    }
});
