//! Fuzzes the checkpoint readers: the restricted pickle, torch zip archives and safetensors.
//! Any input must give Ok or Err, never a panic, hang or out-of-memory.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = moto::checkpoint::pickle::parse(data);
    let _ = moto::checkpoint::torch::parse_torch(data);
    let _ = moto::checkpoint::parse_safetensors(data);
});
