//! Shared test helpers: one GPU for the whole test binary (lavapipe in CI), random inputs,
//! error metrics, fixture paths.
#![allow(dead_code)]

pub mod openpi;

use moto::{Gpu, GpuOptions};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

/// The test GPU, with NaN-poisoned activations. No adapter is a failure, not a skip.
pub fn gpu() -> Arc<Gpu> {
    static GPU: OnceLock<Arc<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| {
        let g = Gpu::new(&GpuOptions {
            kernels: forced_from_env(),
            ..Default::default()
        })
        .unwrap_or_else(|e| panic!("tests need a GPU adapter (lavapipe in CI): {e}"));
        g.set_poison(true);
        eprintln!("test adapter: {}", g.adapter_name());
        g
    })
    .clone()
}

/// Kernel choices the whole test run forces: `MOTO_TEST_FORCE`, a comma-separated list of
/// `moto bench --force` names (`MOTO_TEST_FORCE=kernels-for=gpu,mm-no-tail`), so a run of the
/// suite can check the fixtures through other choices than the adapter's own.
pub fn forced_from_env() -> moto::gpu::KernelOverrides {
    let mut k = moto::gpu::KernelOverrides::default();
    if let Ok(list) = std::env::var("MOTO_TEST_FORCE") {
        for name in list.split(',').filter(|n| !n.trim().is_empty()) {
            k.set(name)
                .unwrap_or_else(|e| panic!("MOTO_TEST_FORCE: {e}"));
        }
    }
    k
}

/// Whether `gpu` makes the default kernel choices (nothing forced).
pub fn default_choices(gpu: &Gpu) -> bool {
    gpu.overrides == Default::default()
}

/// A device of its own making the default kernel choices, whatever the run forces.
pub fn own_default_gpu() -> Arc<Gpu> {
    Gpu::new(&GpuOptions::default()).unwrap()
}

/// Kernel overrides making the choices of an adapter of `kind`.
pub fn for_kind(kind: wgpu::DeviceType) -> moto::gpu::KernelOverrides {
    moto::gpu::KernelOverrides {
        kernels_for: Some(kind),
        ..Default::default()
    }
}

/// A second test GPU making a discrete GPU's kernel choices (buffer weights, tiled and split-K
/// matmuls, 64-invocation workgroups, one workgroup per beam), NaN-poisoned too.
pub fn gpu_choices() -> Arc<Gpu> {
    static G: OnceLock<Arc<Gpu>> = OnceLock::new();
    G.get_or_init(|| {
        let g = Gpu::new(&GpuOptions {
            kernels: for_kind(wgpu::DeviceType::DiscreteGpu),
            ..Default::default()
        })
        .expect("tests need a GPU adapter");
        g.set_poison(true);
        assert_eq!(g.kernel_device(), wgpu::DeviceType::DiscreteGpu);
        if g.info.device_type != wgpu::DeviceType::DiscreteGpu {
            assert!(
                g.adapter_name().contains("kernels for DiscreteGpu"),
                "benchmark tables name the choice: {}",
                g.adapter_name()
            );
        }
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
    let scale = b
        .iter()
        .fold(0f64, |m, &v| m.max(v.abs() as f64))
        .max(1e-30);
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
    std::env::var_os("MOTO_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures"))
}

/// Reads one f32 tensor of a safetensors fixture.
pub fn fixture_f32(file: &str, key: &str) -> (Vec<f32>, Vec<usize>) {
    let bytes = std::fs::read(fixtures().join(file)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st
        .tensor(key)
        .unwrap_or_else(|_| panic!("{file}: no tensor {key}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F32);
    (bytemuck::pod_collect_to_vec(t.data()), t.shape().to_vec())
}

/// Reads an integer (i64) or uint8 fixture tensor as i64.
pub fn fixture_int(file: &str, key: &str) -> (Vec<i64>, Vec<usize>) {
    let bytes = std::fs::read(fixtures().join(file)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let t = st
        .tensor(key)
        .unwrap_or_else(|_| panic!("{file}: no tensor {key}"));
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
    converted_from(&fixtures().join("official"), model, dtype)
}

/// Converts `official/model` (with `official/vit-mae` and `official/t5`) once per test binary
/// into a temporary folder; parallel tests wait for the one converting.
pub fn converted_from(
    official: &std::path::Path,
    model: &str,
    dtype: moto::checkpoint::convert::StoreDType,
) -> PathBuf {
    use std::collections::HashMap;
    use std::sync::Mutex;
    static DIRS: OnceLock<Mutex<HashMap<(PathBuf, String), PathBuf>>> = OnceLock::new();
    static ROOT: OnceLock<tempfile::TempDir> = OnceLock::new();
    let root = ROOT
        .get_or_init(|| tempfile::tempdir().unwrap())
        .path()
        .to_path_buf();
    let name = match dtype {
        moto::checkpoint::convert::StoreDType::F32 => model.to_string(),
        d => format!("{model}.{d:?}"),
    };
    let mut m = DIRS.get_or_init(Default::default).lock().unwrap();
    let n = m.len();
    m.entry((official.to_path_buf(), name.clone()))
        .or_insert_with(|| {
            let out = root.join(format!("{n}.{name}"));
            moto::checkpoint::convert::convert(&moto::checkpoint::convert::ConvertOptions {
                official: official.join(model),
                mae: official.join("vit-mae"),
                t5: Some(official.join("t5")),
                out: out.clone(),
                dtype,
                force: false,
            })
            .unwrap();
            out
        })
        .clone()
}

/// The fixture clip and instruction the expected outputs were made from.
pub const CLIP: &str = "calvin_2786_2850";
pub const INSTR: &str = "pick up the red block";

/// Frames `names` (e.g. "f000") of the fixture clip, preprocessed for a model.
pub fn clip_frames(pre: &moto::config::Preprocess, names: &[&str]) -> Vec<Vec<f32>> {
    names
        .iter()
        .map(|f| {
            moto::image::RgbImage::load(&fixtures().join(format!("inputs/{CLIP}_{f}.png")))
                .unwrap()
                .preprocess(pre)
                .unwrap()
        })
        .collect()
}

/// An integer fixture tensor as token ids.
pub fn ids_of(file: &str, key: &str) -> Vec<u32> {
    fixture_int(file, key).0.iter().map(|&v| v as u32).collect()
}

/// The pretrained GPT fixture's two greedy steps from `p` (ids exact, logits within `tol`);
/// `kv` decodes with the KV cache.
pub fn check_greedy_fixture(
    m: &moto::models::moto_gpt::MotoGpt,
    p: &moto::models::moto_gpt::Prepared,
    kv: bool,
    tol: f64,
    what: &str,
) {
    let ex = "expected/moto_gpt_pretrained.safetensors";
    let mut ids = vec![0u32; 16];
    for s in 0..2 {
        let st = moto::pipelines::generate::greedy_step(m, p, &ids, s, kv).unwrap();
        assert_eq!(
            st.ids,
            ids_of(
                ex,
                &format!("greedy.buffer_len{}.latent_motion_id_preds", s + 1)
            ),
            "{what}: greedy step {s}"
        );
        assert_close(
            &format!("{what}: greedy logits step {s}"),
            &st.logits,
            &fixture_f32(ex, &format!("greedy.buffer_len{}.step_logits", s + 1)).0,
            tol,
        );
        ids[s * 8..(s + 1) * 8].copy_from_slice(&st.ids);
    }
}

/// The tokenizer fixture on frames f000..f020 of the clip: MAE features, M-Former queries,
/// vq_down and the decoder's reconstructions within `tol`, motion token ids exact.
pub fn check_tokenizer_fixture(
    m: &moto::models::tokenizer::LatentMotionTokenizer,
    tol: f64,
    what: &str,
) {
    let fr = clip_frames(&m.cfg.preprocess, &["f000", "f005", "f010", "f015", "f020"]);
    let enc = m.encode(&fr, true).unwrap();
    let d = enc.dump.unwrap();
    let ex = "expected/tokenizer.safetensors";
    assert_close(
        &format!("{what}: MAE"),
        &d.mae,
        &fixture_f32(ex, &format!("{CLIP}.mae_last_hidden_state")).0,
        tol,
    );
    assert_close(
        &format!("{what}: M-Former queries"),
        &d.queries,
        &fixture_f32(ex, &format!("{CLIP}.pairs.mformer_queries")).0,
        tol,
    );
    assert_close(
        &format!("{what}: vq_down"),
        &d.vq_down,
        &fixture_f32(ex, &format!("{CLIP}.pairs.vq_down")).0,
        tol,
    );
    let got: Vec<i64> = enc.ids.iter().flatten().map(|&v| v as i64).collect();
    assert_eq!(
        got,
        fixture_int(ex, &format!("{CLIP}.pairs.indices")).0,
        "{what}: motion token ids"
    );
    let recons: Vec<f32> = m.decode(&fr[..4], &enc.ids).unwrap().concat();
    assert_close(
        &format!("{what}: decode"),
        &recons,
        &fixture_f32(ex, &format!("{CLIP}.decode.recons")).0,
        tol,
    );
}

/// One matmul over `ws.len()` problems in one dispatch (stacked packed weights, strided X and
/// Y) with `variant`: returns (got, the f64 reference).
pub fn batched_matmul(
    g: &Arc<Gpu>,
    variant: moto::ops::matmul::Variant,
    x: &[f32],
    ws: &[Vec<f32>],
    m: usize,
    k: usize,
    n: usize,
) -> (Vec<f32>, Vec<f32>) {
    use moto::ops::matmul::{
        self, Act, Epilogue, MatmulArgs, PackedWeight, WeightLayout, WeightStore,
    };
    let batch = ws.len();
    let packed: Vec<f32> = ws
        .iter()
        .flat_map(|w| matmul::pack_host(w, k, n, WeightLayout::OutIn).unwrap())
        .collect();
    let (kp, np) = (k.div_ceil(4) * 4, n.div_ceil(4) * 4);
    let bt = g.upload_f32("b", &packed, &[batch * kp, np]).unwrap();
    let pw = PackedWeight {
        store: WeightStore::Buffer(bt),
        bias: None,
        k,
        n,
        f16: false,
    };
    let xt = g.upload_f32("x", x, &[batch * m, k]).unwrap();
    let y = g.alloc(&[batch * m, n], moto::gpu::DType::F32).unwrap();
    let mut graph = g.graph();
    matmul::record(
        &mut graph,
        &MatmulArgs {
            x: &xt,
            w: &pw,
            y: &y,
            m,
            batch,
            ldx: k,
            ldy: n,
            sx: m * k,
            sb: kp * np,
            sy: m * n,
            ldr: 0,
            sr: 0,
            epi: Epilogue::default(),
            variant,
        },
    )
    .unwrap();
    let h = graph.read(&y);
    let got = graph.submit().unwrap().f32(h);
    let want = (0..batch)
        .flat_map(|i| {
            moto::ops::reference::matmul(
                &x[i * m * k..(i + 1) * m * k],
                &ws[i],
                None,
                None,
                m,
                k,
                n,
                WeightLayout::OutIn,
                Act::None,
            )
        })
        .collect();
    (got, want)
}
