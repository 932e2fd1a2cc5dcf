//! Shared test helpers: one GPU for the whole test binary (lavapipe in CI), random inputs,
//! error metrics, fixture paths.
#![allow(dead_code)]

use moto::{Gpu, GpuOptions};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

/// The test GPU, with NaN-poisoned activations. No adapter is a failure, not a skip.
pub fn gpu() -> Arc<Gpu> {
    static GPU: OnceLock<Arc<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| {
        let g = Gpu::new(&GpuOptions::default()).unwrap_or_else(|e| panic!("tests need a GPU adapter (lavapipe in CI): {e}"));
        g.set_poison(true);
        eprintln!("test adapter: {}", g.adapter_name());
        g
    })
    .clone()
}

pub fn rand_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut r = SmallRng::seed_from_u64(seed);
    (0..n).map(|_| r.gen_range(-1.0f32..1.0)).collect()
}

/// max |a − b| / max |b|, infinite if any value is NaN or lengths differ.
pub fn max_rel_err(a: &[f32], b: &[f32]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    let scale = b.iter().fold(0f64, |m, &v| m.max(v.abs() as f64)).max(1e-30);
    let mut e = 0f64;
    for (&x, &y) in a.iter().zip(b) {
        if !x.is_finite() || !y.is_finite() {
            return f64::INFINITY;
        }
        e = e.max((x as f64 - y as f64).abs());
    }
    e / scale
}

pub fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f64) {
    let e = max_rel_err(got, want);
    eprintln!("{what}: max rel err {e:.3e}");
    assert!(e <= tol, "{what}: max relative error {e:.3e} > {tol:.0e}");
}

/// `MOTO_FIXTURES`, else tests/fixtures of the source tree (a test binary run elsewhere sets it).
pub fn fixtures() -> PathBuf {
    std::env::var_os("MOTO_FIXTURES").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures"))
}

/// Reads one f32 tensor of a safetensors fixture.
pub fn fixture_f32(file: &str, key: &str) -> (Vec<f32>, Vec<usize>) {
    let bytes = std::fs::read(fixtures().join(file)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(key).unwrap_or_else(|_| panic!("{file}: no tensor {key}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F32);
    (bytemuck::pod_collect_to_vec(t.data()), t.shape().to_vec())
}

/// Reads an integer (i64) or uint8 fixture tensor as i64.
pub fn fixture_int(file: &str, key: &str) -> (Vec<i64>, Vec<usize>) {
    let bytes = std::fs::read(fixtures().join(file)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(key).unwrap_or_else(|_| panic!("{file}: no tensor {key}"));
    let v = match t.dtype() {
        safetensors::Dtype::I64 => bytemuck::pod_collect_to_vec(t.data()),
        safetensors::Dtype::U8 => t.data().iter().map(|&b| b as i64).collect(),
        d => panic!("{key}: dtype {d:?}"),
    };
    (v, t.shape().to_vec())
}

/// Converts an official fixture model once per test binary into a temporary folder.
pub fn converted(model: &str) -> PathBuf {
    converted_as(model, moto::checkpoint::convert::StoreDType::F32)
}

/// Like `converted`, storing the weights as `dtype` (f16 folders sit beside the f32 ones).
pub fn converted_as(model: &str, dtype: moto::checkpoint::convert::StoreDType) -> PathBuf {
    use std::collections::HashMap;
    use std::sync::Mutex;
    static DIRS: OnceLock<Mutex<HashMap<String, PathBuf>>> = OnceLock::new();
    static ROOT: OnceLock<tempfile::TempDir> = OnceLock::new();
    let root = ROOT.get_or_init(|| tempfile::tempdir().unwrap()).path().to_path_buf();
    let name = match dtype {
        moto::checkpoint::convert::StoreDType::F32 => model.to_string(),
        d => format!("{model}.{d:?}"),
    };
    let mut m = DIRS.get_or_init(Default::default).lock().unwrap();
    m.entry(name.clone())
        .or_insert_with(|| {
            let o = fixtures().join("official");
            let out = root.join(&name);
            moto::checkpoint::convert::convert(&moto::checkpoint::convert::ConvertOptions {
                official: o.join(model),
                mae: o.join("vit-mae"),
                t5: Some(o.join("t5")),
                out: out.clone(),
                dtype,
                force: false,
            })
            .unwrap();
            out
        })
        .clone()
}
