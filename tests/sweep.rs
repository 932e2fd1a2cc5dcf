//! Matmul, attention and the norms at random shapes against their f64 references, with the
//! default (CPU-adapter) and a discrete GPU's kernel choices, outputs NaN-poisoned. The shapes
//! lean to sizes one off a power of two or a tile multiple. `MOTO_SWEEP_CASES` (default 12 per
//! op and device) and `MOTO_SWEEP_SEED` widen or move the sweep; a failure prints its seed.
//! (A sweep of this kind found the norm kernel that left rows unwritten under GPU choices.)

mod common;
use common::*;
use moto::ops::attention::{self, Attention};
use moto::ops::matmul::{self, Act, Epilogue, PackedWeight, WeightLayout};
use moto::ops::{norm, reference};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

fn env(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// A size in 1..=max: any, one off a power of two, or one off a multiple of 4, 8, 16 or 64.
fn size(r: &mut SmallRng, max: usize) -> usize {
    let near = |v: usize, r: &mut SmallRng| (v + r.gen_range(0..3)).saturating_sub(1).clamp(1, max);
    match r.gen_range(0..3) {
        0 => r.gen_range(1..=max),
        1 => {
            let p = 1usize << r.gen_range(0..=max.ilog2());
            near(p, r)
        }
        _ => {
            let q = [4, 8, 16, 64][r.gen_range(0..4)].min(max);
            let v = q * r.gen_range(1..=max / q);
            near(v, r)
        }
    }
}

fn vec(r: &mut SmallRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| r.gen_range(-1.0f32..1.0)).collect()
}

fn sweep(
    what: &str,
    mut case: impl FnMut(&std::sync::Arc<moto::Gpu>, &mut SmallRng) -> (String, Vec<f32>, Vec<f32>, f64),
) {
    let (cases, seed) = (env("MOTO_SWEEP_CASES", 12), env("MOTO_SWEEP_SEED", 0x5eed));
    for (d, dev) in [gpu(), gpu_choices()].iter().enumerate() {
        for i in 0..cases {
            let s = seed ^ (i << 8) ^ d as u64;
            let mut r = SmallRng::seed_from_u64(s);
            let (shape, got, want, tol) = case(dev, &mut r);
            let e = max_rel_err(&got, &want);
            assert!(e <= tol, "{what} {shape} on {}: max relative error {e:.3e} > {tol:.0e} (MOTO_SWEEP_SEED={seed}, case {i})", dev.adapter_name());
        }
    }
}

#[test]
fn matmuls_at_random_shapes_match_the_reference() {
    const ACTS: [Act; 5] = [Act::None, Act::Gelu, Act::GeluTanh, Act::Relu, Act::Tanh];
    sweep("matmul", |gpu, r| {
        let (m, k, n) = (size(r, 200), size(r, 400), size(r, 400));
        let f16 = r.gen_bool(0.5) && gpu.caps.f16;
        let layout = if r.gen_bool(0.5) {
            WeightLayout::OutIn
        } else {
            WeightLayout::InOut
        };
        let act = ACTS[r.gen_range(0..5)];
        let (with_bias, with_res) = (r.gen_bool(0.5), r.gen_bool(0.5));
        let (x, w, b, res) = (vec(r, m * k), vec(r, k * n), vec(r, n), vec(r, m * n));
        let wq: Vec<f32> = if f16 {
            w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect()
        } else {
            w.clone()
        };
        let want = reference::matmul(
            &x,
            &wq,
            with_bias.then_some(&b[..]),
            with_res.then_some(&res[..]),
            m,
            k,
            n,
            layout,
            act,
        );
        let xt = gpu.upload_f32("x", &x, &[m, k]).unwrap();
        let rt = gpu.upload_f32("r", &res, &[m, n]).unwrap();
        let pw = PackedWeight::new_as(gpu, "w", &w, k, n, layout, with_bias.then_some(&b[..]), f16)
            .unwrap();
        let mut g = gpu.graph();
        let y = matmul::matmul(
            &mut g,
            &xt,
            &pw,
            Epilogue {
                act: Some(act),
                residual: with_res.then_some(&rt),
            },
        )
        .unwrap();
        let h = g.read(&y);
        let got = g.submit().unwrap().f32(h);
        (
            format!("{m}x{k}x{n} f16={f16} {layout:?} {act:?} bias={with_bias} res={with_res}"),
            got,
            want,
            1e-4,
        )
    });
}

#[test]
fn attention_at_random_shapes_matches_the_reference() {
    sweep("attention", |gpu, r| {
        let (b, nq, nk, heads) = (
            r.gen_range(1..=3),
            size(r, 200),
            size(r, 200),
            r.gen_range(1..=12),
        );
        let d = [4, 8, 12, 16, 20, 32, 64][r.gen_range(0..7)];
        let w = heads * d;
        let (q, k, v) = (vec(r, b * nq * w), vec(r, b * nk * w), vec(r, b * nk * w));
        let causal = r.gen_bool(0.5).then(|| r.gen_range(0..=nk) as i32);
        let scale = 1.0 / (d as f32).sqrt();
        let (qt, kt, vt) = (
            gpu.upload_f32("q", &q, &[b, nq, w]).unwrap(),
            gpu.upload_f32("k", &k, &[b, nk, w]).unwrap(),
            gpu.upload_f32("v", &v, &[b, nk, w]).unwrap(),
        );
        let mut a = Attention::new(&qt, &kt, &vt, b, heads, scale);
        a.causal = causal;
        let mut g = gpu.graph();
        let o = attention::attention(&mut g, &a).unwrap();
        let h = g.read(&o);
        let got = g.submit().unwrap().f32(h);
        let mk = reference::AttnMasking {
            causal: causal.map(i64::from),
            additive: None,
            keep: None,
            key_keep: None,
            bias: None,
        };
        let want: Vec<f32> = (0..b)
            .flat_map(|i| {
                reference::attention(
                    &q[i * nq * w..][..nq * w],
                    &k[i * nk * w..][..nk * w],
                    &v[i * nk * w..][..nk * w],
                    nq,
                    nk,
                    heads,
                    d,
                    scale as f64,
                    &mk,
                )
            })
            .collect();
        (
            format!("batch {b}, {nq} queries, {nk} keys, {heads} heads of {d}, causal {causal:?}"),
            got,
            want,
            1e-4,
        )
    });
}

#[test]
fn norms_at_random_shapes_match_the_reference() {
    sweep("norm", |gpu, r| {
        let (rows, d) = (size(r, 300), size(r, 1100));
        let rms = r.gen_bool(0.5);
        let (x, gm, bt) = (vec(r, rows * d), vec(r, d), vec(r, d));
        let want = reference::norm(&x, &gm, (!rms).then_some(&bt[..]), d, 1e-6);
        let (xt, gt, btt) = (
            gpu.upload_f32("x", &x, &[rows, d]).unwrap(),
            gpu.upload_f32("g", &gm, &[d]).unwrap(),
            gpu.upload_f32("b", &bt, &[d]).unwrap(),
        );
        let mut g = gpu.graph();
        let y = if rms {
            norm::rms_norm(&mut g, &xt, &gt, 1e-6).unwrap()
        } else {
            norm::layer_norm(&mut g, &xt, &gt, &btt, 1e-6).unwrap()
        };
        let h = g.read(&y);
        let got = g.submit().unwrap().f32(h);
        (format!("{rows}x{d} rms={rms}"), got, want, 1e-4)
    });
}
