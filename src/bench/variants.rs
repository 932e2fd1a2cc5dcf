//! The matmul's default kernel choice against every other kernel the device can run at a
//! shape, measured interleaved: each round times every candidate once, in an order that
//! rotates from round to round, so that a shared host's swings fall on all of them alike. A
//! row gives a candidate's median over the rounds, its fastest and slowest round, and its
//! speed relative to the default's in the same rounds (`vs_default` > 1: faster than the
//! default). The plan is right at a shape where no candidate beats the default by more than
//! the rounds' spread.

use super::*;
use crate::ops::matmul::{self, Epilogue, Variant};

/// The shapes compared: the models' main matmul shapes (MAE, GPT FFN, decoding rows).
pub const VARIANT_SHAPES: &[(usize, usize, usize)] = &[
    (197, 1024, 1024),
    (197, 1024, 4096),
    (233, 768, 3072),
    (16, 768, 3072),
    (5, 768, 3072),
    (1, 768, 768),
];

/// Timed rounds per shape.
const ROUNDS: usize = 5;

/// The kernels `gpu` can run for an M-row matmul with `f16` weights, besides the default
/// (`Variant::Auto`), each with its label. Candidates the weight's storage refuses are
/// dropped when they are first recorded.
fn candidates(gpu: &Gpu, m: usize) -> Vec<(Variant, String)> {
    let mut v = Vec::new();
    if gpu.kernel_device() == wgpu::DeviceType::Cpu {
        if gpu.caps.subgroup.is_some() {
            v.push((Variant::Subgroup, "matmul_sg (chosen groups)".into()));
            v.push((Variant::Subgroup2, "matmul_sg2".into()));
            v.push((Variant::Subgroup4, "matmul_sg4".into()));
        }
        if m <= 8 {
            v.push((Variant::Portable(m as u32), format!("matmul TM {m}")));
        }
    } else {
        for tr in [1, 2, 4] {
            v.push((
                Variant::Tiled(tr),
                format!("matmul_tiled {}-row tiles", 16 * tr),
            ));
        }
        if m <= 16 {
            v.push((Variant::SplitK(m as u32), "matmul_splitk".into()));
        }
        if gpu.caps.subgroup.is_some() {
            v.push((Variant::Subgroup, "matmul_sg".into()));
        }
        if gpu.caps.coop && m > 16 {
            v.push((Variant::Coop, "matmul_coop".into()));
        }
    }
    v
}

/// Rows of the default and every candidate at (m, k, n), f32 or `f16` weights.
pub fn variant_rows(
    gpu: &Arc<Gpu>,
    (m, k, n): (usize, usize, usize),
    f16: bool,
    peak: f64,
) -> Result<Vec<Row>> {
    let (x, w) = matmul_operands(gpu, (m, k, n), f16)?;
    let flops = 2.0 * m as f64 * k as f64 * n as f64;
    let reps = reps_for(flops / 20e9 * 1e3, 100.0);
    let time = |v: Variant| {
        time_graph(gpu, 1, reps, |g| {
            matmul::matmul_variant(g, &x, &w, Epilogue::default(), v).map(drop)
        })
    };
    let mut all = vec![(Variant::Auto, "default".to_string())];
    for (v, label) in candidates(gpu, m) {
        // Built and run once: refused candidates (a weight storage they do not read) drop out.
        if time(v).is_ok() {
            all.push((v, label));
        }
    }
    time(Variant::Auto)?;
    let mut ms = vec![Vec::with_capacity(ROUNDS); all.len()];
    for round in 0..ROUNDS {
        for i in 0..all.len() {
            let c = (i + round) % all.len();
            ms[c].push(time(all[c].0)?);
        }
    }
    // Per round, the default's time over each candidate's: how much faster the candidate ran.
    let ratios = |c: usize| -> f64 {
        let mut r: Vec<f64> = ms[0].iter().zip(&ms[c]).map(|(d, t)| d / t).collect();
        median(&mut r)
    };
    let weights = if f16 { "f16" } else { "f32" };
    Ok(all
        .iter()
        .enumerate()
        .map(|(c, (_, label))| {
            let mut v = ms[c].clone();
            let med = median(&mut v);
            let gflops = flops / (med * 1e6);
            Row {
                kernel: format!("matmul variant: {label}"),
                m: Some(m),
                k: Some(k),
                n: Some(n),
                ms: med,
                ms_range: Some([
                    v.iter().copied().fold(f64::INFINITY, f64::min),
                    v.iter().copied().fold(0.0, f64::max),
                ]),
                gflops: Some(gflops),
                peak_share: Some(gflops / peak),
                vs_default: Some(ratios(c)),
                weights: Some(weights.into()),
                ..Row::on(gpu, "")
            }
        })
        .collect())
}
