//! Kernel benchmarks (`moto bench kernels`, `cargo bench`): ms, GFLOP/s or GB/s, and the share
//! of the adapter's arithmetic peak measured by an FMA probe on the same adapter.

use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Gpu, Graph, KernelDesc, Tensor};
use crate::ops::attention::{self, Attention};
use crate::ops::matmul::{self, Epilogue, PackedWeight, Variant, WeightLayout};
use crate::ops::norm;
use std::sync::Arc;
use std::time::Instant;

/// One benchmark result row.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Row {
    /// The stage or kernel (`moto bench --json` names it `stage`, with ms, gflops, dispatches
    /// and adapter, so that runs compare by script).
    #[serde(rename = "stage")]
    pub kernel: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub m: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub k: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shape: Option<String>,
    pub ms: f64,
    /// Fastest and slowest of the timed runs whose median is `ms` (stage rows): how far this
    /// host's speed moved during the row.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ms_range: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gflops: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gbps: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_share: Option<f64>,
    /// Dispatches recorded for one run of a stage.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dispatches: Option<usize>,
    /// Graph submissions of one run of a stage.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub submissions: Option<u64>,
    /// Host ms of one run spent recording, encoding and submitting its graphs (median), while
    /// the GPU waits for them: what a fast GPU cannot hide.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_ms: Option<f64>,
    /// Share of the stage's GPU time spent in matmul kernels (timestamp queries).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matmul_share: Option<f64>,
    /// The stage's main matmul shape (its FFN up-projection, the most FLOPs of any matmul) and
    /// the stage's GFLOP/s as a share of the engine's matmul GFLOP/s there, in the same run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub main_matmul: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vs_matmul: Option<f64>,
    /// How many times faster than its baseline measured in the same run (the KV-cache decode
    /// against the official full recompute).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speedup: Option<f64>,
    /// GPU memory held (weights and inputs + activation pool) and peak host RSS since the
    /// table began, MiB.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gpu_mib: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rss_mib: Option<f64>,
    /// Storage of the stage's weights ("f32" or "f16"), for model stages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
    pub adapter: String,
    /// Per-kernel GPU-time table of the profiled run (with MOTO_PROFILE=1), printed under the row.
    #[serde(skip)]
    pub profile: Option<String>,
}

impl Row {
    /// A row for `kernel` on `gpu`'s adapter, every measurement empty.
    pub fn on(gpu: &Gpu, kernel: &str) -> Row {
        Row { kernel: kernel.into(), adapter: gpu.adapter_name(), ..Default::default() }
    }

    /// Adds what a [`census`] of the stage found.
    fn with(self, c: Census) -> Row {
        Row { dispatches: Some(c.dispatches), submissions: Some(c.submissions), host_ms: Some(c.host_ms), matmul_share: c.matmul_share, profile: c.profile, ..self }
    }
}

/// Starts the peak RSS count again from the current RSS (Linux: `5` into clear_refs), so that
/// each table of a full `moto bench` reports its own peak, not an earlier table's.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Peak resident set size of this process in MiB (Linux), if known.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn gpu_mib(gpu: &Gpu) -> f64 {
    (gpu.held_bytes() + gpu.pool_bytes()) as f64 / (1 << 20) as f64
}

/// Per-kernel totals of a profiled submission, largest first (printed with MOTO_PROFILE=1).
pub fn profile_table(times: &[crate::gpu::KernelTime]) -> String {
    let mut by: std::collections::BTreeMap<&str, (usize, f64)> = Default::default();
    for t in times {
        let e = by.entry(t.label).or_default();
        e.0 += 1;
        e.1 += t.ms;
    }
    let total: f64 = times.iter().map(|t| t.ms).sum();
    let mut v: Vec<_> = by.into_iter().collect();
    v.sort_by(|a, b| b.1 .1.total_cmp(&a.1 .1));
    let mut s = format!("  {:<16} {:>6} {:>10} {:>6}\n", "kernel", "calls", "ms", "share");
    for (k, (n, ms)) in v {
        s.push_str(&format!("  {k:<16} {n:>6} {ms:>10.2} {:>5.1}%\n", 100.0 * ms / total.max(1e-12)));
    }
    s
}

/// Share of GPU time in matmul kernels among profiled kernel `times`, and their per-kernel table
/// when MOTO_PROFILE=1.
fn share_of(times: &[crate::gpu::KernelTime]) -> (Option<f64>, Option<String>) {
    let table = std::env::var("MOTO_PROFILE").is_ok_and(|v| v == "1").then(|| profile_table(times));
    let total: f64 = times.iter().map(|t| t.ms).sum();
    let mm: f64 = times.iter().filter(|t| t.label.starts_with("matmul")).map(|t| t.ms).sum();
    ((total > 0.0).then(|| mm / total), table)
}

/// [`share_of`] for one profiled run of `body`.
fn matmul_share(gpu: &Arc<Gpu>, body: &mut impl FnMut(&mut Graph) -> Result<()>) -> Result<(Option<f64>, Option<String>)> {
    if !gpu.caps.timestamp {
        return Ok((None, None));
    }
    let mut g = gpu.graph();
    body(&mut g)?;
    let (_, times) = g.submit_profiled()?;
    Ok(share_of(&times))
}

/// What one call of `f` (a forward that submits its own graphs) costs in dispatches and
/// submissions, and the share of its GPU time in matmul (one more, profiled call).
#[derive(Clone, Debug, Default)]
pub struct Census {
    pub dispatches: usize,
    pub submissions: u64,
    /// Host ms of the counted call (see [`Row::host_ms`]).
    pub host_ms: f64,
    pub matmul_share: Option<f64>,
    pub profile: Option<String>,
}

pub fn census(gpu: &Gpu, mut f: impl FnMut() -> Result<()>) -> Result<Census> {
    let (d0, s0, h0) = (gpu.dispatched(), gpu.submissions(), gpu.host_ms());
    f()?;
    let (dispatches, submissions, host_ms) = ((gpu.dispatched() - d0) as usize, gpu.submissions() - s0, gpu.host_ms() - h0);
    let (matmul_share, profile) = if gpu.caps.timestamp { share_of(&gpu.profiled(f)?.1) } else { (None, None) };
    Ok(Census { dispatches, submissions, host_ms, matmul_share, profile })
}

/// The engine's matmul at a stage's main shape (M, K, N), random weights read from memory as
/// a stage reads its own (see `RefMatmul::w`), timed in rounds
/// paired with the stage's own runs: on a shared host the speed moves by up to 2x within
/// minutes, so a ratio of two medians measured at different moments says little.
pub struct MainMatmul {
    /// Weights stored as f16, as in the stages compared.
    f16: bool,
    refs: std::collections::HashMap<(usize, usize, usize), RefMatmul>,
}

struct RefMatmul {
    x: Tensor,
    /// Distinct weights of [`REF_WEIGHT_BYTES`] in all, used in turn: a stage reads each of its
    /// weights once per call, from memory, so a reference that reuses one weight from the
    /// host's caches would time a speed no stage can reach (16×768×3072 on lavapipe: 64.8
    /// GFLOP/s with one weight, 56.0 cycling through 200 MB; BENCHMARKS.md twenty-first set).
    w: Vec<PackedWeight>,
    /// ms of one matmul, measured once (sets how many make a submission of a given length).
    est_ms: f64,
}

/// Bytes of distinct weights a reference matmul cycles through: more than a host's last-level
/// cache (32 MiB on the EPYC hosts measured), as a model's weights are.
const REF_WEIGHT_BYTES: usize = 64 << 20;

/// A stage timed against its reference matmul: median ms of the stage's runs, and the median
/// over rounds of (stage GFLOP/s) / (matmul GFLOP/s) of the same round.
pub struct Paired {
    pub ms: f64,
    /// Fastest and slowest run.
    pub range: [f64; 2],
    pub vs_matmul: f64,
    pub shape: (usize, usize, usize),
    /// Median host ms per run (see [`Row::host_ms`]).
    pub host_ms: f64,
}

impl Paired {
    pub fn apply(&self, r: &mut Row) {
        let (m, k, n) = self.shape;
        r.main_matmul = Some(format!("{m}x{k}x{n}"));
        r.vs_matmul = Some(self.vs_matmul);
        r.host_ms = Some(self.host_ms);
        r.ms_range = Some(self.range);
    }
}

impl MainMatmul {
    pub fn new(f16: bool) -> Self {
        MainMatmul { f16, refs: Default::default() }
    }

    /// Wall ms of one timed submission of matmuls at `shape` lasting about `target_ms` (built
    /// and warmed up on first use), and how many matmuls it ran.
    fn time_matmuls(&mut self, gpu: &Arc<Gpu>, (m, k, n): (usize, usize, usize), target_ms: f64) -> Result<(f64, usize)> {
        let r = match self.refs.entry((m, k, n)) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                let x = gpu.upload_f32("x", &random_vec(m * k, 1), &[m, k])?;
                let count = (REF_WEIGHT_BYTES / (k * n * if self.f16 { 2 } else { 4 })).max(1);
                let w = (0..count)
                    .map(|i| PackedWeight::new_as(gpu, "w", &random_vec(k * n, 2 + i as u64), k, n, WeightLayout::OutIn, Some(&random_vec(n, 3)), self.f16))
                    .collect::<Result<_>>()?;
                let mut r = RefMatmul { x, w, est_ms: 1.0 };
                submit_matmuls(gpu, &r, 1)?;
                r.est_ms = submit_matmuls(gpu, &r, 1)?;
                e.insert(r)
            }
        };
        let reps = reps_for(r.est_ms, target_ms);
        Ok((submit_matmuls(gpu, r, reps)?, reps))
    }

    /// Times `stage` (`flops` per call) `runs` times after a warm-up call. Each run sits between
    /// two timed submissions of the matmul at `shape`, each about a quarter of the stage's time
    /// (100 ms to 2 s): the host's speed swings within seconds, and a ratio is only as good as
    /// the two sides' sharing the same moments (one 100 ms matmul after each run read a GPT pass
    /// at 72–98% of the matmul on the same build, BENCHMARKS.md twentieth set).
    pub fn paired(&mut self, gpu: &Arc<Gpu>, runs: usize, flops: f64, shape: (usize, usize, usize), mut stage: impl FnMut() -> Result<()>) -> Result<Paired> {
        let (m, k, n) = shape;
        let mm_flops = 2.0 * (m * k * n) as f64;
        let side = |stage_ms: f64| (stage_ms / 4.0).clamp(100.0, 2000.0);
        let t0 = Instant::now();
        stage()?;
        let mut last = t0.elapsed().as_secs_f64() * 1e3; // with pipeline builds: capped by `side`
        let (mut ms, mut ratio, mut host) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..runs.max(1) {
            let (before_ms, before_n) = self.time_matmuls(gpu, shape, side(last))?;
            let (t0, h0) = (Instant::now(), gpu.host_ms());
            stage()?;
            let t = t0.elapsed().as_secs_f64() * 1e3;
            host.push(gpu.host_ms() - h0);
            let (after_ms, after_n) = self.time_matmuls(gpu, shape, side(t))?;
            let mm = (before_ms + after_ms) / (before_n + after_n) as f64;
            ms.push(t);
            ratio.push((flops / t) / (mm_flops / mm));
            last = t;
        }
        Ok(Paired { range: range(&ms), ms: median(&mut ms), vs_matmul: median(&mut ratio), shape, host_ms: median(&mut host) })
    }
}

/// Wall ms of one submission of `reps` matmuls.
fn submit_matmuls(gpu: &Arc<Gpu>, r: &RefMatmul, reps: usize) -> Result<f64> {
    let mut g = gpu.graph();
    for i in 0..reps {
        matmul::matmul(&mut g, &r.x, &r.w[i % r.w.len()], Epilogue::default())?;
    }
    let t0 = Instant::now();
    g.submit()?;
    Ok(t0.elapsed().as_secs_f64() * 1e3)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Smallest and largest of `v`.
fn range(v: &[f64]) -> [f64; 2] {
    v.iter().fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], &x| [lo.min(x), hi.max(x)])
}

/// Deterministic pseudo-random values in [-1, 1) (xorshift), so benchmarks need no RNG crate.
pub fn random_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Median wall time (ms) of `runs` submissions of a graph that records `body` `reps` times,
/// divided by `reps`; one warm-up run first (pipelines, JIT, pool).
pub fn time_graph(gpu: &Arc<Gpu>, runs: usize, reps: usize, mut body: impl FnMut(&mut Graph) -> Result<()>) -> Result<f64> {
    let mut once = |reps: usize| -> Result<f64> {
        let mut g = gpu.graph();
        for _ in 0..reps {
            body(&mut g)?;
        }
        let t0 = Instant::now();
        g.submit()?;
        Ok(t0.elapsed().as_secs_f64() * 1e3 / reps as f64)
    };
    once(1)?;
    let mut v: Vec<f64> = (0..runs.max(1)).map(|_| once(reps)).collect::<Result<_>>()?;
    Ok(median(&mut v))
}

/// Picks repetitions so one timed submission takes roughly `target_ms`.
fn reps_for(est_ms: f64, target_ms: f64) -> usize {
    ((target_ms / est_ms.max(1e-3)).ceil() as usize).clamp(1, 200)
}

/// Source of the FMA probe (peak.wgsl) with `chains` vec4 chains of `depth` nested FMAs each.
pub fn peak_source(chains: usize, depth: usize) -> String {
    const SRC: &str = include_str!("../shaders/peak.wgsl");
    let body: String = (0..chains)
        .map(|c| {
            let chain = (0..depth).fold(format!("a[{c}]"), |e, _| format!("fma({e}, m, k)"));
            format!("a[{c}] = {chain};\n        ")
        })
        .collect();
    let line = SRC.lines().find(|l| l.ends_with("//@BODY")).expect("peak.wgsl marks its body");
    SRC.replace(line.trim_start(), body.trim_end()).replace("const CHAINS: u32 = 8u;", &format!("const CHAINS: u32 = {chains}u;"))
}

/// Chains × depth of the probe shapes; [`peak_gflops`] reports the fastest. On llvmpipe (Zen 5
/// host, 2 cores) 8 × 8 read 268–284 GFLOP/s, 16 × 8 291–293, 32 × 4 375–377, at 256- and
/// 512-bit vectors alike.
pub const PEAK_SHAPES: [(usize, usize); 3] = [(8, 8), (16, 8), (32, 4)];

/// GFLOP/s of the FMA probe: the adapter's arithmetic ceiling for f32, the fastest of the
/// [`PEAK_SHAPES`] (best of 5 runs each).
pub fn peak_gflops(gpu: &Arc<Gpu>) -> Result<f64> {
    let threads = 64 * 256;
    let iters = 1024u32; // loop trips
    let out = gpu.alloc(&[threads * 4], DType::F32)?;
    let p = crate::ops::params(&[iters]);
    let mut peak = 0f64;
    for (chains, depth) in PEAK_SHAPES {
        let source = crate::ops::generated("peak", &[chains as u64, depth as u64], || peak_source(chains, depth));
        let k = KernelDesc { name: "peak", source, entry: "main", bindings: &[BindKind::ReadWrite] };
        // Best of several runs: the ceiling is what the adapter can do on a quiet moment.
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            best = best.min(time_graph(gpu, 1, 1, |g| g.dispatch(&k, &[], &[], &[Binding::T(&out)], &p, [256, 1, 1]))?);
        }
        let flops = 2.0 * 4.0 * (chains * depth) as f64 * iters as f64 * threads as f64; // 2 FLOPs · vec4
        peak = peak.max(flops / (best * 1e6));
    }
    Ok(peak)
}

pub const MATMUL_SHAPES: &[(usize, usize, usize)] =
    &[(197, 1024, 1024), (197, 1024, 4096), (197, 4096, 1024), (403, 768, 768), (233, 768, 3072), (1, 768, 768), (5, 768, 3072), (2048, 2048, 2048)];

fn matmul_row(gpu: &Arc<Gpu>, m: usize, k: usize, n: usize, peak: f64, runs: usize, f16: bool) -> Result<Row> {
    matmul_row_as(gpu, (m, k, n), peak, runs, f16, Variant::Auto, if f16 { "matmul (f16 weights)" } else { "matmul" })
}

/// [`matmul_row`] of kernel `variant`, named `label`.
fn matmul_row_as(gpu: &Arc<Gpu>, (m, k, n): (usize, usize, usize), peak: f64, runs: usize, f16: bool, variant: Variant, label: &str) -> Result<Row> {
    let x = gpu.upload_f32("x", &random_vec(m * k, 1), &[m, k])?;
    let w = PackedWeight::new_as(gpu, "w", &random_vec(k * n, 2), k, n, WeightLayout::OutIn, Some(&random_vec(n, 3)), f16)?;
    let flops = 2.0 * m as f64 * k as f64 * n as f64;
    let est = flops / 20e9 * 1e3;
    let ms = time_graph(gpu, runs, reps_for(est, 300.0), |g| matmul::matmul_variant(g, &x, &w, Epilogue::default(), variant).map(drop))?;
    let gflops = flops / (ms * 1e6);
    Ok(Row {
        kernel: label.into(),
        m: Some(m),
        k: Some(k),
        n: Some(n),
        ms,
        gflops: Some(gflops),
        peak_share: Some(gflops / peak),
        ..Row::on(gpu, "")
    })
}

fn layernorm_row(gpu: &Arc<Gpu>, rows: usize, d: usize, runs: usize) -> Result<Row> {
    let x = gpu.upload_f32("x", &random_vec(rows * d, 4), &[rows, d])?;
    let gamma = gpu.upload_f32("g", &random_vec(d, 5), &[d])?;
    let beta = gpu.upload_f32("b", &random_vec(d, 6), &[d])?;
    let ms = time_graph(gpu, runs, 50, |g| norm::layer_norm(g, &x, &gamma, &beta, 1e-12).map(drop))?;
    let bytes = (rows * d * 4 * 2) as f64;
    Ok(Row {
        kernel: "layernorm".into(),
        shape: Some(format!("{rows}x{d}")),
        ms,
        gbps: Some(bytes / (ms * 1e6)),
        ..Row::on(gpu, "")
    })
}

fn attention_row(gpu: &Arc<Gpu>, heads: usize, n: usize, d: usize, peak: f64, runs: usize) -> Result<Row> {
    // A fused QKV projection (N, 3·H·d), read in place as the models' attention reads it (on
    // CPU adapters K and V through a texture copy, which the time includes).
    let w = heads * d;
    let qkv: Tensor = gpu.upload_f32("qkv", &random_vec(n * 3 * w, 7), &[n, 3 * w])?;
    let a = Attention::fused_qkv(&qkv, 1, n, heads, d, 1.0 / (d as f32).sqrt());
    let ms = time_graph(gpu, runs, 5, |g| attention::attention(g, &a).map(drop))?;
    let flops = 4.0 * (n * n * d * heads) as f64;
    let gflops = flops / (ms * 1e6);
    Ok(Row {
        kernel: "attention".into(),
        shape: Some(format!("heads {heads}, N {n}, d {d}")),
        ms,
        gflops: Some(gflops),
        peak_share: Some(gflops / peak),
        ..Row::on(gpu, "")
    })
}

/// The kernel table: FMA peak, matmul at the Moto shapes, LayerNorm, attention.
/// `quick` drops the 2048³ matmul (for smoke runs).
pub fn kernels(gpu: &Arc<Gpu>, quick: bool, mut on_row: impl FnMut(&Row)) -> Result<Vec<Row>> {
    let runs = 5;
    let peak = peak_gflops(gpu)?;
    let mut rows = vec![Row {
        kernel: "fma_peak".into(),
        ms: 0.0,
        gflops: Some(peak),
        peak_share: Some(1.0),
        ..Row::on(gpu, "")
    }];
    on_row(&rows[0]);
    // Kernel choices measured on this adapter (ops/tune.rs), as a model load makes them.
    crate::ops::tune::prepare(gpu, 4096, 403);
    for &(m, k, n) in MATMUL_SHAPES {
        if quick && m == 2048 {
            continue;
        }
        let r = matmul_row(gpu, m, k, n, peak, runs, false)?;
        on_row(&r);
        rows.push(r);
    }
    for &(m, k, n) in &[(197, 1024, 1024), (5, 768, 3072), (2048, 2048, 2048)] {
        if quick && m == 2048 {
            continue;
        }
        let r = matmul_row(gpu, m, k, n, peak, runs, true)?;
        on_row(&r);
        rows.push(r);
    }
    // The f32 texture kernels of two, four and eight column groups side by side, where eight
    // are a choice (costs and padding pick between them per shape).
    if crate::ops::tune::sg8_applies(gpu) {
        for &(m, k, n) in &[(197, 1024, 1024), (233, 768, 3072)] {
            for (v, label) in [(Variant::Subgroup2, "matmul (sg2)"), (Variant::Subgroup4, "matmul (sg4)"), (Variant::Subgroup8, "matmul (sg8)")] {
                let r = matmul_row_as(gpu, (m, k, n), peak, runs, false, v, label)?;
                on_row(&r);
                rows.push(r);
            }
        }
    }
    for r in [layernorm_row(gpu, 197, 1024, runs)?, attention_row(gpu, 16, 197, 64, peak, runs)?, attention_row(gpu, 12, 403, 64, peak, runs)?] {
        on_row(&r);
        rows.push(r);
    }
    Ok(rows)
}

/// A fixed-width text line for a row.
pub fn format_row(r: &Row) -> String {
    let what = match (r.m, r.k, r.n, &r.shape) {
        (Some(m), Some(k), Some(n), _) => format!("{m}x{k}x{n}"),
        (_, _, _, Some(s)) => s.clone(),
        _ => String::new(),
    };
    let rate = match (r.gflops, r.gbps) {
        (Some(g), _) => format!("{g:8.1} GFLOP/s"),
        (_, Some(b)) => format!("{b:8.1} GB/s   "),
        _ => String::new(),
    };
    let mut extra = r.peak_share.map_or(String::new(), |s| format!("{:5.1}% of FMA peak", s * 100.0));
    if let Some([lo, hi]) = r.ms_range {
        extra.push_str(&format!(" (runs {lo:.1}–{hi:.1} ms)"));
    }
    if let Some(d) = r.dispatches {
        extra.push_str(&format!(" {d:4} dispatches"));
    }
    if let Some(s) = r.submissions.filter(|&s| s != 1) {
        extra.push_str(&format!(" ({s} submissions)"));
    }
    if let Some(h) = r.host_ms {
        extra.push_str(&format!(" host {h:.2} ms"));
    }
    if let Some(s) = r.matmul_share {
        extra.push_str(&format!(" {:4.0}% in matmul", s * 100.0));
    }
    if let (Some(v), Some(shape)) = (r.vs_matmul, &r.main_matmul) {
        extra.push_str(&format!(" {:4.0}% of matmul {shape}", v * 100.0));
    }
    if let Some(w) = r.weights.as_ref().filter(|w| *w != "f32") {
        extra.push_str(&format!(" {w} weights"));
    }
    if let (Some(g), Some(h)) = (r.gpu_mib, r.rss_mib) {
        extra.push_str(&format!(" gpu {g:.0} MiB, rss {h:.0} MiB"));
    }
    let line = format!("{:<34} {:<20} {:>10.1} ms {rate} {extra}", r.kernel, what, r.ms);
    match &r.profile {
        Some(t) => format!("{line}\n{}", t.trim_end()),
        None => line,
    }
}

/// FLOPs of a ViT stack over `b` sequences of `n` tokens (matmuls + QKᵀ + PV).
pub fn vit_flops(v: &crate::config::VitStack, b: usize, n: usize) -> f64 {
    vit_flops_keep(v, b, n, n)
}

/// [`vit_flops`] with the last layer computing only `keep` rows per sequence (QKV over all n).
pub fn vit_flops_keep(v: &crate::config::VitStack, b: usize, n: usize, keep: usize) -> f64 {
    let (h, f) = (v.hidden as f64, v.intermediate as f64);
    let layer = |n: f64, q: f64| 6.0 * n * h * h + 2.0 * q * h * h + 4.0 * q * h * f + 4.0 * q * n * h;
    let (n, keep) = (n as f64, keep as f64);
    b as f64 * (v.layers.saturating_sub(1) as f64 * layer(n, n) + if v.layers > 0 { layer(n, keep) } else { 0.0 })
}

/// FLOPs of the MAE on one frame: the ViT over the patches and `[CLS]`, and the patch embedding.
pub fn mae_flops(c: &crate::config::MaeConfig) -> f64 {
    vit_flops(&c.vit, 1, c.num_patches() + 1) + 2.0 * (c.num_patches() * c.channels * c.patch_size.pow(2) * c.vit.hidden) as f64
}

/// One stage row: median ms of `runs` timed submissions after a warm-up, each paired with a
/// run of the matmul at `main` (the stage's main shape), GFLOP/s, dispatches.
pub fn stage_row(gpu: &Arc<Gpu>, mm: &mut MainMatmul, stage: &str, flops: f64, runs: usize, main: (usize, usize, usize), mut body: impl FnMut(&mut Graph) -> Result<()>) -> Result<Row> {
    let mut g = gpu.graph();
    body(&mut g)?;
    let dispatches = g.dispatch_count();
    drop(g);
    let paired = mm.paired(gpu, runs, flops, main, || {
        let mut g = gpu.graph();
        body(&mut g)?;
        g.submit().map(drop)
    })?;
    let (share, profile) = matmul_share(gpu, &mut body)?;
    let ms = paired.ms;
    let mut r = Row {
        kernel: stage.into(),
        ms,
        gflops: Some(flops / (ms * 1e6)),
        dispatches: Some(dispatches),
        submissions: Some(1),
        matmul_share: share,
        profile,
        gpu_mib: Some(gpu_mib(gpu)),
        rss_mib: peak_rss_mib(),
        ..Row::on(gpu, "")
    };
    paired.apply(&mut r);
    Ok(r)
}

/// Weight storage of the model stages: f16 where asked for and the adapter has SHADER_F16 (and
/// `MOTO_FORCE_F32` is not set), as `Weights` decides when a model loads.
fn stage_dtype(gpu: &Gpu, f16: bool) -> &'static str {
    let force_f32 = std::env::var("MOTO_FORCE_F32").is_ok_and(|v| v != "0" && !v.is_empty());
    if f16 && gpu.caps.f16 && !force_f32 {
        "f16"
    } else {
        "f32"
    }
}

/// `moto bench tokenizer`: MAE on one frame, M-Former + VQ on one pair, decode of one frame, at
/// the released sizes with random weights (stored as f16 with `f16`, where the adapter can).
pub fn tokenizer(gpu: &Arc<Gpu>, runs: usize, f16: bool, mut on_row: impl FnMut(&Row)) -> Result<Vec<Row>> {
    use crate::config::{presets, Converted, Model, Sources, FORMAT_VERSION};
    use crate::models::tokenizer::LatentMotionTokenizer;
    use crate::ops::{matmul::Act, vq};
    reset_peak_rss();
    let dtype = stage_dtype(gpu, f16);
    let cfg = presets::tokenizer();
    let conv = Converted {
        format_version: FORMAT_VERSION,
        dtype: dtype.into(),
        model: Model::LatentMotionTokenizer(cfg.clone()),
        sources: Sources::default(),
        mae_prefix: "image_encoder.".into(),
        t5_prefix: None,
    };
    let m = LatentMotionTokenizer::from_weights(gpu, &conv, crate::checkpoint::random_weights(&conv, 1))?;
    let s = cfg.mae.image_size;
    let ch = cfg.mae.channels;
    let frame = gpu.upload_f32("frame", &random_vec(ch * s * s, 2), &[1, ch, s, s])?;
    let pair = gpu.upload_f32("pair", &random_vec(2 * ch * s * s, 3), &[2, ch, s, s])?;
    let t = cfg.mae.num_patches() + 1;
    let mae_flops = mae_flops(&cfg.mae);
    let mut rows = Vec::new();
    let mut mm = MainMatmul::new(dtype == "f16");
    let mut r = stage_row(gpu, &mut mm, "tokenizer.mae (1 frame)", mae_flops, runs, (t, cfg.mae.vit.hidden, cfg.mae.vit.intermediate), |g| m.image_encoder.forward(g, &frame).map(drop))?;
    r.weights = Some(dtype.into());
    on_row(&r);
    rows.push(r);
    let mut g = gpu.graph();
    let feats = m.image_encoder.forward(&mut g, &pair)?;
    g.submit()?;
    let mf = &cfg.m_former;
    let mf_flops = vit_flops_keep(&mf.vit, 1, m.m_former.seq_len(), mf.query_num) + 2.0 * (2 * t * mf.input_hidden * mf.vit.hidden) as f64;
    let mf_main = (m.m_former.seq_len(), mf.vit.hidden, mf.vit.intermediate);
    let mut r = stage_row(gpu, &mut mm, "tokenizer.m_former+vq (1 pair)", mf_flops, runs, mf_main, |g| {
        let o = m.m_former.forward(g, &feats, 2, false)?;
        let z = m.vq_down_0.forward(g, &o.queries, Some(Act::Tanh), None)?;
        let z = m.vq_down_2.forward(g, &z, None, None)?;
        vq::nearest(g, &z, &m.codebook, false).map(drop)
    })?;
    r.weights = Some(dtype.into());
    on_row(&r);
    rows.push(r);
    let d = &cfg.decoder;
    let codes = gpu.upload_f32("codes", &random_vec(d.query_num * cfg.codebook_dim, 4), &[d.query_num, cfg.codebook_dim])?;
    let dec_flops = vit_flops(&d.vit, 1, d.num_patches) + 2.0 * (d.num_patches * d.vit.hidden * (d.channels * d.patch_size.pow(2) * 2) + d.query_num * d.vit.hidden * d.vit.hidden) as f64;
    let mut r = stage_row(gpu, &mut mm, "tokenizer.decode (1 frame)", dec_flops, runs, (d.num_patches, d.vit.hidden, d.vit.intermediate), |g| m.decoder.forward(g, &frame, &codes).map(drop))?;
    r.weights = Some(dtype.into());
    on_row(&r);
    rows.push(r);
    Ok(rows)
}

/// Median wall-clock ms of `runs` calls after one warm-up call, and the fastest and slowest.
pub fn time_fn(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, [f64; 2])> {
    f()?;
    let mut v = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t0 = Instant::now();
        f()?;
        v.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok((median(&mut v), range(&v)))
}

/// [`row`] for a stage timed by [`time_fn`]: its median and the range of its runs.
fn timed_row(gpu: &Gpu, stage: &str, (ms, range): (f64, [f64; 2]), flops: Option<f64>, note: String) -> Row {
    Row { ms_range: Some(range), ..row(gpu, stage, ms, flops, note) }
}

fn row(gpu: &Gpu, stage: &str, ms: f64, flops: Option<f64>, note: String) -> Row {
    Row {
        kernel: stage.into(),
        shape: Some(note),
        ms,
        gflops: flops.map(|f| f / (ms * 1e6)),
        gpu_mib: Some(gpu_mib(gpu)),
        rss_mib: peak_rss_mib(),
        ..Row::on(gpu, "")
    }
}

/// GPT-trunk FLOPs for one pass over N tokens (moto-architecture.md §9).
pub fn gpt_flops(c: &crate::config::MotoGptConfig, n: usize, lang: usize) -> f64 {
    gpt_flops_keep(c, n, lang, n)
}

/// [`gpt_flops`] with the last layer computing only the last `keep` rows past their keys and
/// values (`MotoGpt::forward_rows_keep`).
pub fn gpt_flops_keep(c: &crate::config::MotoGptConfig, n: usize, lang: usize, keep: usize) -> f64 {
    let g = &c.gpt;
    let (e, f) = (g.n_embd as f64, g.n_inner as f64);
    // Query q of n attends to at most n keys; causal masking is not subtracted (as before).
    let layer = |n: f64, q: f64| 6.0 * n * e * e + 2.0 * q * e * e + 4.0 * q * e * f + 4.0 * q * n * e;
    let (nf, kf) = (n as f64, keep as f64);
    let trunk = g.n_layer.saturating_sub(1) as f64 * layer(nf, nf) + if g.n_layer > 0 { layer(nf, kf) } else { 0.0 };
    let embeds = 2.0 * (lang * c.lang_feat_dim * c.hidden_size + (c.mae.num_patches() + 1) * c.patch_feat_dim * c.hidden_size) as f64;
    trunk + embeds
}

/// The T5 tokenizer [`gpt`] reads: the one shipped with the demo models (the benchmark's
/// weights are random). Checked before a run, so a relocated binary fails before it benchmarks.
pub fn tokenizer_path() -> Result<std::path::PathBuf> {
    let path = crate::shipped_weights_dir().join("demo/moto_gpt_pretrained/tokenizer.json");
    if !path.exists() {
        return Err(Error::file(&path, "the GPT benchmark reads the shipped T5 tokenizer; point MOTO_WEIGHTS at the weights/ folder of the source tree"));
    }
    Ok(path)
}

/// `moto bench gpt` / `moto bench policy`: T5, MAE, one GPT pass, a policy step (MLMP 1) and a
/// greedy 2-step latent decode with and without the KV cache, at the released sizes with random
/// weights (a 12-token instruction), stored as f16 with `f16` where the adapter can.
pub fn gpt(gpu: &Arc<Gpu>, runs: usize, f16: bool, mut on_row: impl FnMut(&Row)) -> Result<Vec<Row>> {
    use crate::config::{presets, Converted, Model, Sources, FORMAT_VERSION};
    use crate::models::moto_gpt::MotoGpt;
    use crate::models::text::TextTokenizer;
    use crate::pipelines::generate::{decode_step, full_forward, greedy_steps, Decoding};
    use crate::pipelines::policy::{Policy, PolicyOptions};
    reset_peak_rss();
    let dtype = stage_dtype(gpu, f16);
    let tok_path = tokenizer_path()?;
    let mk = |act_pred: bool, chunk: usize| -> Result<MotoGpt> {
        let conv = Converted {
            format_version: FORMAT_VERSION,
            dtype: dtype.into(),
            model: Model::MotoGpt(presets::moto_gpt(act_pred, chunk)),
            sources: Sources::default(),
            mae_prefix: "model_vision.".into(),
            t5_prefix: Some("model_lang.".into()),
        };
        MotoGpt::from_weights(gpu, &conv, crate::checkpoint::random_weights(&conv, 7), TextTokenizer::load(&tok_path)?)
    };
    let instruction = "pick up the red block and put it in the drawer";
    let mut rows = Vec::new();
    let mut emit = |r: Row, rows: &mut Vec<Row>| {
        let r = Row { weights: Some(dtype.into()), ..r };
        on_row(&r);
        rows.push(r);
    };
    let t0 = Instant::now();
    let policy = Policy::new(mk(true, 3)?, PolicyOptions { chunk: Some(5), ..Default::default() })?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let m = &policy.gpt;
    let (s, ch) = (m.image_size(), m.cfg.mae.channels);
    let frame = random_vec(ch * s * s, 11);
    emit(row(gpu, "policy build (random host weights: generate, pack, upload)", load_ms, None, String::new()), &mut rows);
    // First call: every pipeline of the step is built (in parallel) and compiled by the driver,
    // but those that earlier tables on this device built already (counted apart).
    let (t0, cached) = (Instant::now(), gpu.pipeline_count());
    policy.step_in(&mut Default::default(), &frame, instruction)?;
    let built = gpu.pipeline_count() - cached;
    emit(row(gpu, "policy first step (pipelines built + compiled)", t0.elapsed().as_secs_f64() * 1e3, None, format!("{built} pipelines new, {cached} built before")), &mut rows);
    let ids = m.text.encode(instruction)?;
    let l = ids.len();
    let ones = vec![1u32; l];
    let t5_flops = 2.0 * m.cfg.t5.layers as f64 * (l * m.cfg.t5.d_model * (4 * m.cfg.t5.heads * m.cfg.t5.d_kv + 2 * m.cfg.t5.d_ff)) as f64;
    let mut mm = MainMatmul::new(dtype == "f16");
    let t5 = || {
        let mut g = gpu.graph();
        m.model_lang.forward(&mut g, &ids, &ones, 1, l)?;
        g.submit().map(drop)
    };
    let pr = mm.paired(gpu, runs, t5_flops, (l, m.cfg.t5.d_model, m.cfg.t5.d_ff), t5)?;
    let mut r = row(gpu, "t5 (L tokens)", pr.ms, Some(t5_flops), format!("L = {l}")).with(census(gpu, t5)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let px = gpu.upload_f32("frame", &frame, &[1, ch, s, s])?;
    let mae_flops = mae_flops(&m.cfg.mae);
    let mae = || {
        let mut g = gpu.graph();
        m.model_vision.forward(&mut g, &px)?;
        g.submit().map(drop)
    };
    let mae_main = (m.cfg.mae.num_patches() + 1, m.cfg.mae.vit.hidden, m.cfg.mae.vit.intermediate);
    let pr = mm.paired(gpu, runs, mae_flops, mae_main, mae)?;
    let mut r = row(gpu, "mae (1 frame)", pr.ms, Some(mae_flops), String::new()).with(census(gpu, mae)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let p = m.prepare(&frame, instruction, false)?;
    let n = p.layout.n;
    let zeros = vec![0u32; m.cfg.sequence_length * m.cfg.per_latent_motion_len];
    let pass = || full_forward(m, &p, &zeros, false).map(drop);
    let flops = gpt_flops_keep(&m.cfg, n, 0, n - p.layout.n_cond) - 2.0 * ((m.cfg.mae.num_patches() + 1) * m.cfg.patch_feat_dim * m.cfg.hidden_size) as f64;
    let pr = mm.paired(gpu, runs, flops, (n, m.cfg.gpt.n_embd, m.cfg.gpt.n_inner), pass)?;
    let mut r = row(gpu, "gpt pass (RT-1 layout)", pr.ms, Some(flops), format!("N = {n}")).with(census(gpu, pass)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let step = || policy.step_in(&mut Default::default(), &frame, instruction).map(drop);
    let acts = m.cfg.sequence_length * m.cfg.chunk_size;
    let step_flops = mae_flops + gpt_flops_keep(&m.cfg, p.layout.n_cond + acts, l, acts);
    let pr = mm.paired(gpu, runs, step_flops, mae_main, step)?;
    let mut r = row(gpu, "policy step (MLMP 1)", pr.ms, Some(step_flops), "T5 cached per instruction; latent slots left out".into()).with(census(gpu, step)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let mut policy = policy;
    policy.opts.mlmp = 0;
    let step0 = || policy.step_in(&mut Default::default(), &frame, instruction).map(drop);
    let timed = time_fn(runs, step0)?;
    emit(timed_row(gpu, "policy step (MLMP 0: greedy latents, KV cache)", timed, None, "actions from the decoding rows".into()).with(census(gpu, step0)?), &mut rows);
    drop(policy);
    let pre = mk(false, 3)?;
    let pp = pre.prepare(&frame, instruction, false)?;
    let decode = |kv: bool| -> Result<(f64, [f64; 2])> {
        time_fn(runs, || greedy_steps(&pre, &pp, &zeros, 0..pre.cfg.sequence_length, kv).map(drop))
    };
    let beam_step = || decode_step(&pre, &pp, &zeros, 0, &Decoding::Beam(5), true).map(drop);
    let beam = time_fn(runs, beam_step)?;
    emit(timed_row(gpu, "beam-5 step, KV cache", beam, None, "selection on the GPU".into()).with(census(gpu, beam_step)?), &mut rows);
    let with = decode(true)?;
    let without = decode(false)?;
    let c = census(gpu, || greedy_steps(&pre, &pp, &zeros, 0..pre.cfg.sequence_length, true).map(drop))?;
    let speedup = without.0 / with.0;
    let kv_row = timed_row(gpu, "greedy 2-step decode, KV cache", with, None, format!("{speedup:.1}x faster than full recompute")).with(c);
    emit(Row { speedup: Some(speedup), ..kv_row }, &mut rows);
    emit(timed_row(gpu, "greedy 2-step decode, no KV cache", without, Some(16.0 * gpt_flops(&pre.cfg, pp.layout.n, 0)), "16 full GPT passes (official flow)".into()), &mut rows);
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::Row;

    #[test]
    fn a_kept_last_layer_counts_only_the_rows_it_computes() {
        use crate::config::presets;
        let close = |a: f64, b: f64| assert!((a - b).abs() <= 1e-12 * b, "{a} vs {b}");
        let v = presets::tokenizer().m_former.vit;
        let (h, f, l) = (v.hidden as f64, v.intermediate as f64, v.layers as f64);
        // Per layer: QKV over all n rows; attention output, FFN and QKᵀ/PV over the q rows.
        let layer = |n: f64, q: f64| 2.0 * n * h * 3.0 * h + 2.0 * q * h * h + 2.0 * 2.0 * q * h * f + 2.0 * 2.0 * q * n * h;
        close(super::vit_flops_keep(&v, 2, 403, 8), 2.0 * ((l - 1.0) * layer(403.0, 403.0) + layer(403.0, 8.0)));
        close(super::vit_flops(&v, 1, 197), l * layer(197.0, 197.0));
        let c = presets::moto_gpt(true, 3);
        let g = &c.gpt;
        let (e, fi) = (g.n_embd as f64, g.n_inner as f64);
        let gl = |n: f64, q: f64| 2.0 * n * e * 3.0 * e + 2.0 * q * e * e + 4.0 * q * e * fi + 4.0 * q * n * e;
        let embeds = super::gpt_flops(&c, 237, 12) - g.n_layer as f64 * gl(237.0, 237.0);
        close(super::gpt_flops_keep(&c, 237, 12, 24), (g.n_layer as f64 - 1.0) * gl(237.0, 237.0) + gl(237.0, 24.0) + embeds);
        assert!(super::gpt_flops_keep(&c, 237, 12, 24) < super::gpt_flops(&c, 237, 12));
    }

    /// `--json` rows carry the keys a comparison script reads; absent values are left out.
    #[test]
    fn json_rows_name_stage_ms_gflops_dispatches_and_adapter() {
        let r = Row { kernel: "mae (1 frame)".into(), ms: 2367.5, gflops: Some(52.0), dispatches: Some(172), adapter: "llvmpipe".into(), ..Row::default() };
        let v: serde_json::Value = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(v["stage"], "mae (1 frame)");
        assert_eq!(v["ms"], 2367.5);
        assert_eq!(v["gflops"], 52.0);
        assert_eq!(v["dispatches"], 172);
        assert_eq!(v["adapter"], "llvmpipe");
        assert!(v.get("kernel").is_none() && v.get("host_ms").is_none() && v.get("ms_range").is_none(), "{v}");
    }

    /// Each table's peak RSS starts from the RSS at its start, not from the process's peak.
    #[test]
    fn the_peak_rss_starts_again_with_each_table() {
        super::reset_peak_rss();
        let Some(start) = super::peak_rss_mib() else { return };
        {
            let big = vec![1u8; 256 << 20];
            std::hint::black_box(&big);
        }
        let after = super::peak_rss_mib().unwrap();
        if after < start + 200.0 {
            eprintln!("skipped: /proc/self/clear_refs does not reset the peak here ({start} → {after} MiB)");
            return;
        }
        super::reset_peak_rss();
        let now = super::peak_rss_mib().unwrap();
        assert!(now < after - 200.0, "peak {now} MiB after the reset, {after} before");
    }

    /// A stage row gives the fastest and slowest of its runs beside their median.
    #[test]
    fn stage_rows_carry_the_range_of_their_runs() {
        let runs = [812.0, 746.5, 790.25, 903.0, 760.0];
        assert_eq!(super::range(&runs), [746.5, 903.0]);
        let r = Row { kernel: "mae (1 frame)".into(), ms: super::median(&mut runs.clone()), ms_range: Some(super::range(&runs)), ..Row::default() };
        assert_eq!(r.ms, 790.25);
        let v: serde_json::Value = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(v["ms_range"], serde_json::json!([746.5, 903.0]));
        let line = super::format_row(&r);
        assert!(line.contains(" 790.2 ms ") && line.contains("(runs 746.5–903.0 ms)"), "{line}");
    }
}
