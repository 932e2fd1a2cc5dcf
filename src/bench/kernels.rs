//! The kernel table (`moto bench kernels`): the FMA probe, matmul at the Moto shapes (f32 and
//! f16 weights), LayerNorm and attention.

use super::*;

crate::uniform! {
    /// peak.wgsl's `Params`.
    pub struct PeakParams {
        pub iters: u32, pub _p0: u32, pub _p1: u32, pub _p2: u32,
    }
}

/// Source of the FMA probe (peak.wgsl) with `chains` vec4 chains of `depth` nested FMAs each.
pub fn peak_source(chains: usize, depth: usize) -> Result<String> {
    const SRC: &str = include_str!("../../shaders/peak.wgsl");
    let body: String = (0..chains)
        .map(|c| {
            let chain = (0..depth).fold(format!("a[{c}]"), |e, _| format!("fma({e}, m, k)"));
            format!("a[{c}] = {chain};\n        ")
        })
        .collect();
    crate::ops::template::fill(
        "peak.wgsl",
        SRC,
        &[("CHAINS", &format!("{chains}u")), ("BODY", body.trim_end())],
    )
}

/// Chains × depth of the probe shapes; [`peak_gflops`] reports the fastest: which shape a
/// compiler keeps in registers differs by host.
pub const PEAK_SHAPES: [(usize, usize); 3] = [(8, 8), (16, 8), (32, 4)];

/// GFLOP/s of the FMA probe: the adapter's arithmetic ceiling for f32, the fastest of the
/// [`PEAK_SHAPES`] (best of 5 runs each).
pub fn peak_gflops(gpu: &Arc<Gpu>) -> Result<f64> {
    let threads = 64 * 256;
    let iters = 1024u32; // loop trips
    let out = gpu.alloc(&[threads * 4], DType::F32)?;
    let p = crate::ops::uniform::Uniform::bytes(&PeakParams {
        iters,
        ..Default::default()
    });
    let mut peak = 0f64;
    for (chains, depth) in PEAK_SHAPES {
        let source = crate::ops::generated("peak", &[chains as u64, depth as u64], || {
            peak_source(chains, depth)
        })?;
        let k = KernelDesc {
            name: "peak",
            source,
            entry: "main",
            bindings: &[BindKind::ReadWrite],
        };
        // Best of several runs: the ceiling is what the adapter can do on a quiet moment.
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            best = best.min(time_graph(gpu, 1, 1, |g| {
                g.dispatch(&k, &[], &[Binding::T(&out)], &p, [256, 1, 1])
            })?);
        }
        let flops = 2.0 * 4.0 * (chains * depth) as f64 * iters as f64 * threads as f64; // 2 FLOPs · vec4
        peak = peak.max(flops / (best * 1e6));
    }
    Ok(peak)
}

pub const MATMUL_SHAPES: &[(usize, usize, usize)] = &[
    (197, 1024, 1024),
    (197, 1024, 4096),
    (197, 4096, 1024),
    (403, 768, 768),
    (233, 768, 3072),
    (1, 768, 768),
    (5, 768, 3072),
    (2048, 2048, 2048),
];

/// Random X (M, K) and a packed K × N weight with a bias (f32 or `f16`), as the benchmarks time.
pub(super) fn matmul_operands(
    gpu: &Arc<Gpu>,
    (m, k, n): (usize, usize, usize),
    f16: bool,
) -> Result<(Tensor, PackedWeight)> {
    let x = gpu.upload_f32("x", &random_vec(m * k, 1), &[m, k])?;
    let w = PackedWeight::new_as(
        gpu,
        "w",
        &random_vec(k * n, 2),
        k,
        n,
        WeightLayout::OutIn,
        Some(&random_vec(n, 3)),
        f16,
    )?;
    Ok((x, w))
}

fn matmul_row(
    gpu: &Arc<Gpu>,
    m: usize,
    k: usize,
    n: usize,
    peak: f64,
    runs: usize,
    f16: bool,
) -> Result<Row> {
    matmul_row_as(
        gpu,
        (m, k, n),
        peak,
        runs,
        f16,
        Variant::Auto,
        if f16 {
            "matmul (f16 weights)"
        } else {
            "matmul"
        },
    )
}

/// [`matmul_row`] of kernel `variant`, named `label`.
fn matmul_row_as(
    gpu: &Arc<Gpu>,
    (m, k, n): (usize, usize, usize),
    peak: f64,
    runs: usize,
    f16: bool,
    variant: Variant,
    label: &str,
) -> Result<Row> {
    let (x, w) = matmul_operands(gpu, (m, k, n), f16)?;
    let flops = 2.0 * m as f64 * k as f64 * n as f64;
    let est = flops / 20e9 * 1e3;
    let ms = time_graph(gpu, runs, reps_for(est, 300.0), |g| {
        matmul::matmul_variant(g, &x, &w, Epilogue::default(), variant).map(drop)
    })?;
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
    let ms = time_graph(gpu, runs, 50, |g| {
        norm::layer_norm(g, &x, &gamma, &beta, 1e-12).map(drop)
    })?;
    let bytes = (rows * d * 4 * 2) as f64;
    Ok(Row {
        kernel: "layernorm".into(),
        shape: Some(format!("{rows}x{d}")),
        ms,
        gbps: Some(bytes / (ms * 1e6)),
        ..Row::on(gpu, "")
    })
}

fn attention_row(
    gpu: &Arc<Gpu>,
    heads: usize,
    n: usize,
    d: usize,
    peak: f64,
    runs: usize,
) -> Result<Row> {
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
    for r in [
        layernorm_row(gpu, 197, 1024, runs)?,
        attention_row(gpu, 16, 197, 64, peak, runs)?,
        attention_row(gpu, 12, 403, 64, peak, runs)?,
    ] {
        on_row(&r);
        rows.push(r);
    }
    // The default kernel choice against every other the device runs, interleaved.
    for &shape in super::variants::VARIANT_SHAPES {
        for f16 in [false, true] {
            for r in super::variants::variant_rows(gpu, shape, f16, peak)? {
                on_row(&r);
                rows.push(r);
            }
        }
    }
    Ok(rows)
}
