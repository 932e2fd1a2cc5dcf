//! Every kernel against its CPU f64 reference on fresh random inputs of awkward sizes, with
//! outputs NaN-poisoned before the dispatch (tests/common: `gpu()`).

mod common;
use common::*;
use moto::gpu::DType;
use moto::ops::attention::{self, Attention, AttnKernel, Mask, RelBias, View};
use moto::ops::matmul::{self, Act, Epilogue, MatmulArgs, PackedWeight, Variant, WeightLayout};
use moto::ops::{beam, elementwise, embed, norm, patch, reference, softmax, vq};
use moto::Error;

const ACTS: [Act; 5] = [Act::None, Act::Gelu, Act::GeluTanh, Act::Relu, Act::Tanh];

fn variants() -> Vec<Variant> {
    let mut v = vec![
        Variant::Portable(1),
        Variant::Portable(2),
        Variant::Portable(5),
        Variant::Portable(8),
        Variant::Tiled(1),
        Variant::Tiled(2),
        Variant::Tiled(4),
        Variant::SplitK(1),
        Variant::SplitK(3),
        Variant::SplitK(16),
    ];
    if gpu().caps.subgroup.is_some() {
        v.push(Variant::Subgroup);
        v.push(Variant::Subgroup2);
        // Four column groups: f32 texture weights only (refusals tested).
        v.push(Variant::Subgroup4);
    }
    v
}

#[test]
fn matmul_matches_reference_for_awkward_sizes_layouts_and_epilogues() {
    let gpu = gpu();
    let shapes = [
        (1, 17, 5),
        (12, 20, 37),
        (17, 33, 29),
        (197, 64, 71),
        (40, 130, 9),
        (3, 8, 4),
        (33, 1, 7),
        (56, 12, 14),
        (130, 24, 20),
        (250, 8, 9),
    ];
    let mut seed = 0;
    for &(m, k, n) in &shapes {
        for layout in [WeightLayout::OutIn, WeightLayout::InOut] {
            for (ai, &act) in ACTS.iter().enumerate() {
                seed += 1;
                let x = rand_vec(m * k, seed);
                let w = rand_vec(k * n, seed + 100);
                let b = rand_vec(n, seed + 200);
                let r = rand_vec(m * n, seed + 300);
                let with_bias = ai % 2 == 0;
                let with_res = ai % 3 == 1;
                let want = reference::matmul(
                    &x,
                    &w,
                    with_bias.then_some(&b[..]),
                    with_res.then_some(&r[..]),
                    m,
                    k,
                    n,
                    layout,
                    act,
                );
                let xt = gpu.upload_f32("x", &x, &[m, k]).unwrap();
                // Weights alternate between a buffer and a texture (CPU adapters hold f32
                // weights as textures; the buffer kernels are what GPUs run).
                let texture = ai % 2 == 1 && gpu.caps.storage_texture;
                let pw = PackedWeight::new_in(
                    &gpu,
                    "w",
                    &w,
                    k,
                    n,
                    layout,
                    with_bias.then_some(&b[..]),
                    false,
                    texture,
                )
                .unwrap();
                let rt = gpu.upload_f32("r", &r, &[m, n]).unwrap();
                for v in variants() {
                    // The activation is a specialization of the shared epilogue (finish() in
                    // matmul_common.wgsl, the same code in every kernel): the portable kernels
                    // cover all five; the subgroup kernels, larger to compile, cover none, ReLU
                    // (a run-time flag of ACT 0) and GELU (with a residual), the two-, four- and
                    // eight-column-group ones in one layout (four and eight on textures only).
                    let wide = matches!(v, Variant::Subgroup4);
                    let other_act = matches!(act, Act::GeluTanh | Act::Tanh);
                    if (v == Variant::Subgroup2 && (other_act || layout == WeightLayout::InOut))
                        || (v == Variant::Subgroup && other_act)
                        || (wide && (other_act || layout == WeightLayout::InOut))
                    {
                        continue;
                    }
                    if wide && !texture {
                        let err = matmul::matmul_variant(
                            &mut gpu.graph(),
                            &xt,
                            &pw,
                            Epilogue::default(),
                            v,
                        )
                        .unwrap_err();
                        assert!(err.to_string().contains("texture"), "{err}");
                        continue;
                    }
                    if matches!(v, Variant::Tiled(_) | Variant::SplitK(_)) && texture {
                        continue; // the GPU kernels read buffer weights (refusals tested below)
                    }
                    let mut g = gpu.graph();
                    let epi = Epilogue {
                        act: Some(act),
                        residual: with_res.then_some(&rt),
                    };
                    let y = matmul::matmul_variant(&mut g, &xt, &pw, epi, v).unwrap();
                    let h = g.read(&y);
                    let got = g.submit().unwrap().f32(h);
                    assert_close(&format!("matmul {m}x{k}x{n} {layout:?} {act:?} bias={with_bias} res={with_res} {v:?} texture={texture}"), &got, &want, 1e-5);
                }
            }
        }
    }
    let cpu = gpu.kernel_device() == wgpu::DeviceType::Cpu
        && gpu.caps.storage_texture
        && !gpu.overrides.mm_no_tex;
    let pw = PackedWeight::new(
        &gpu,
        "w",
        &rand_vec(6 * 10, 1),
        6,
        10,
        WeightLayout::OutIn,
        None,
    )
    .unwrap();
    assert_eq!(
        pw.buffer().is_none(),
        cpu,
        "f32 weights are textures on CPU adapters only"
    );
}

#[test]
fn matmul_batched_with_strides() {
    let gpu = gpu();
    let (batch, m, k, n) = (3, 19, 24, 13);
    let x = rand_vec(batch * m * k, 7);
    let ws: Vec<Vec<f32>> = (0..batch).map(|i| rand_vec(k * n, 70 + i as u64)).collect();
    for v in variants()
        .into_iter()
        .filter(|&v| !matches!(v, Variant::Subgroup4))
    {
        let (got, want) = batched_matmul(&gpu, v, &x, &ws, m, k, n);
        assert_close(&format!("batched matmul {v:?}"), &got, &want, 1e-5);
    }
}

/// The split-K kernel's 32 k slices at K past 2·32 k4 steps (several steps per slice, the last
/// ones partial) and K below one step per slice, rows past its row tile, f32 and f16 weights.
#[test]
fn matmul_splitk_sums_every_k_slice() {
    let gpu = gpu();
    for &(m, k, n, tm) in &[
        (1, 300, 37, 1),
        (16, 520, 70, 16),
        (7, 257, 9, 3),
        (3, 6, 40, 4),
    ] {
        let x = rand_vec(m * k, 21);
        let w = rand_vec(k * n, 22);
        let b = rand_vec(n, 23);
        let xt = gpu.upload_f32("x", &x, &[m, k]).unwrap();
        for f16 in [false, true] {
            let wr: Vec<f32> = if f16 {
                w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect()
            } else {
                w.clone()
            };
            let pw = PackedWeight::new_in(
                &gpu,
                "w",
                &w,
                k,
                n,
                WeightLayout::OutIn,
                Some(&b),
                f16,
                false,
            )
            .unwrap();
            let mut g = gpu.graph();
            let y = matmul::matmul_variant(
                &mut g,
                &xt,
                &pw,
                Epilogue {
                    act: Some(Act::Relu),
                    residual: None,
                },
                Variant::SplitK(tm),
            )
            .unwrap();
            let h = g.read(&y);
            let got = g.submit().unwrap().f32(h);
            assert_close(
                &format!("split-K matmul {m}x{k}x{n} TM {tm} f16={f16}"),
                &got,
                &reference::matmul(
                    &x,
                    &wr,
                    Some(&b),
                    None,
                    m,
                    k,
                    n,
                    WeightLayout::OutIn,
                    Act::Relu,
                ),
                1e-5,
            );
        }
    }
}

#[test]
fn gelu_erf_is_accurate_to_a_few_ulps() {
    let gpu = gpu();
    let xs: Vec<f32> = (0..4001).map(|i| -10.0 + i as f32 * 0.005).collect();
    let n = xs.len();
    let xt = gpu.upload_f32("x", &xs, &[n, 1]).unwrap();
    let one = PackedWeight::new(&gpu, "one", &[1.0], 1, 1, WeightLayout::OutIn, None).unwrap();
    let mut g = gpu.graph();
    let y = matmul::matmul(
        &mut g,
        &xt,
        &one,
        Epilogue {
            act: Some(Act::Gelu),
            residual: None,
        },
    )
    .unwrap();
    let h = g.read(&y);
    let got = g.submit().unwrap().f32(h);
    let (mut worst, mut worst_rel) = (0f64, 0f64);
    for (&x, &yv) in xs.iter().zip(&got) {
        let want = reference::activate(x as f64, Act::Gelu);
        // An erf error of 1e-7 gives 0.5·|x|·1e-7 in GELU, plus f32 rounding of the result.
        let tol = 0.5 * (x.abs() as f64) * 1e-7 + want.abs() * 2.4e-7 + 1e-12;
        let err = (yv as f64 - want).abs();
        worst = worst.max(err / tol);
        assert!(err <= tol, "gelu({x}) = {yv}, want {want}");
        // Relative too, into the negative tail (GELU(-10) = 7.6e-23), against erfc: under 6e-7
        // (about 5 ulps) from x = -2 on, then growing with the argument of exp (lavapipe: 1.2e-6
        // at -3, 2.1e-6 at -5, 8.9e-6 at -10). The fdlibm erf this kernel had, returning
        // 1 + erf, read 1.1e-5 at -3, 4e-2 at -5 and 0 below -5.5.
        let rel = err / want.abs().max(f64::MIN_POSITIVE);
        let bound = match x {
            x if x >= -2.0 => 6e-7,
            x if x >= -6.0 => 3e-6,
            _ => 1e-5,
        };
        if x >= -2.0 {
            worst_rel = worst_rel.max(rel);
        }
        assert!(
            rel <= bound,
            "gelu({x}) = {yv}, want {want}: relative error {rel:.2e}"
        );
    }
    eprintln!("gelu: worst error / tolerance = {worst:.3}, worst relative error from x = -2 {worst_rel:.2e}");
}

#[test]
fn layer_norm_and_rms_norm_match_reference() {
    let gpu = gpu();
    for &(rows, d, eps) in &[
        (7, 1000, 1e-12f32),
        (197, 37, 1e-5),
        (1, 3, 1e-6),
        (65, 64, 1e-12),
        (203, 96, 1e-6),
        (9, 5, 1e-5),
        (30, 128, 1e-5),
    ] {
        // Offset the values so a one-pass E[x²]−E[x]² variance would lose precision.
        let x: Vec<f32> = rand_vec(rows * d, d as u64)
            .iter()
            .map(|v| v + 30.0)
            .collect();
        let gm: Vec<f32> = rand_vec(d, 1).iter().map(|v| 1.0 + 0.1 * v).collect();
        let bt = rand_vec(d, 2);
        let xt = gpu.upload_f32("x", &x, &[rows, d]).unwrap();
        let gt = gpu.upload_f32("g", &gm, &[d]).unwrap();
        let btt = gpu.upload_f32("b", &bt, &[d]).unwrap();
        // (65 and 203 rows: 8 rows per one-subgroup workgroup on CPU adapters, the last
        // workgroup partly filled; 7 rows: 3 per workgroup.) Auto is the subgroup kernel where
        // the subgroup size is fixed, with vec4 rows held in registers where the width is a
        // multiple of 4, read on CPU adapters from a queue copy of the rows into a texture
        // where rows are 256-byte multiples (64 floats here); SubgroupPasses reads them from the
        // buffer in each pass; Scalar is the same with f32 loads.
        let mut bits = vec![];
        for kernel in [
            norm::NormKernel::Auto,
            norm::NormKernel::SubgroupPasses,
            norm::NormKernel::Workgroup,
            norm::NormKernel::Scalar,
        ] {
            let mut g = gpu.graph();
            let ln = norm::record(&mut g, &xt, &gt, Some(&btt), eps, false, kernel).unwrap();
            let rms = norm::record(&mut g, &xt, &gt, None, eps, true, kernel).unwrap();
            let (h1, h2) = (g.read(&ln), g.read(&rms));
            let out = g.submit().unwrap();
            assert_close(
                &format!("layernorm {rows}x{d} eps {eps} {kernel:?}"),
                &out.f32(h1),
                &reference::norm(&x, &gm, Some(&bt), d, eps as f64),
                1e-5,
            );
            assert_close(
                &format!("rmsnorm {rows}x{d} {kernel:?}"),
                &out.f32(h2),
                &reference::norm(&x, &gm, None, d, eps as f64),
                1e-5,
            );
            bits.push(
                [out.f32(h1), out.f32(h2)]
                    .map(|v| v.iter().map(|f| f.to_bits()).collect::<Vec<u32>>()),
            );
        }
        // The register-row kernel sums in the same order as the one that reads the row per pass.
        assert!(
            bits[0] == bits[1],
            "layernorm {rows}x{d}: Auto and SubgroupPasses differ in bits"
        );
    }
    // Width a multiple of 4 but the rows (or γ, β) 1–3 elements into their buffers: the vec4
    // loads would read the wrong elements, so these take the f32 loads.
    let (rows, d) = (17, 64);
    let x: Vec<f32> = rand_vec(rows * d + 4, 7).iter().map(|v| v + 30.0).collect();
    let p = rand_vec(2 * d + 3, 8);
    let xt = gpu.upload_f32("x", &x, &[rows * d + 4]).unwrap();
    let pt = gpu.upload_f32("p", &p, &[2 * d + 3]).unwrap();
    // (x 4 floats in: vec4 loads, on CPU adapters from a texture copy starting there.)
    for (xo, go, bo) in [
        (1, 0, 0),
        (3, 0, 0),
        (0, 1, 0),
        (0, 0, 2),
        (2, 3, 1),
        (4, 0, 0),
    ] {
        let (xv, gv, bv) = (
            xt.offset_view(xo, &[rows, d]),
            pt.offset_view(go, &[d]),
            pt.offset_view(d + bo, &[d]),
        );
        let want = reference::norm(
            &x[xo..xo + rows * d],
            &p[go..go + d],
            Some(&p[d + bo..d + bo + d]),
            d,
            1e-5,
        );
        let mut g = gpu.graph();
        let ln = norm::record(
            &mut g,
            &xv,
            &gv,
            Some(&bv),
            1e-5,
            false,
            norm::NormKernel::Auto,
        )
        .unwrap();
        let h = g.read(&ln);
        assert_close(
            &format!("layernorm {rows}x{d}, offsets x {xo} γ {go} β {bo}"),
            &g.submit().unwrap().f32(h),
            &want,
            1e-5,
        );
    }
}

#[test]
fn softmax_log_softmax_and_argmax_first_index() {
    let gpu = gpu();
    for &(rows, n) in &[(5, 128), (3, 1), (9, 257)] {
        let mut x: Vec<f32> = rand_vec(rows * n, n as u64)
            .iter()
            .map(|v| v * 8.0)
            .collect();
        if n > 2 {
            // Row 0: an exact tie for the maximum at columns 1 and 2: the first must win.
            x[1] = 50.0;
            x[2] = 50.0;
        }
        let xt = gpu.upload_f32("x", &x, &[rows, n]).unwrap();
        let mut g = gpu.graph();
        let s = softmax::softmax(&mut g, &xt).unwrap();
        let ls = softmax::log_softmax(&mut g, &xt).unwrap();
        let am = softmax::argmax(&mut g, &xt).unwrap();
        let (h1, h2, h3) = (g.read(&s), g.read(&ls), g.read(&am));
        let out = g.submit().unwrap();
        assert_close(
            "softmax",
            &out.f32(h1),
            &reference::softmax(&x, n, false),
            1e-5,
        );
        assert_close(
            "log_softmax",
            &out.f32(h2),
            &reference::softmax(&x, n, true),
            1e-5,
        );
        assert_eq!(out.u32(h3), reference::argmax(&x, n));
        if n > 2 {
            assert_eq!(out.u32(h3)[0], 1);
        }
    }
}

/// Runs `a` with every kernel that applies and checks they agree; returns the first result.
fn run_attention(a: &mut Attention) -> Vec<f32> {
    let gpu = gpu();
    let mut kernels = vec![AttnKernel::Scalar];
    if a.head_dim.is_multiple_of(4) {
        kernels.push(AttnKernel::Vec4);
        if gpu.caps.subgroup.is_some() {
            kernels.extend(
                [(1, 1), (2, 4), (4, 2), (1, 8)]
                    .map(|(queries, keys)| AttnKernel::SubgroupTile { queries, keys }),
            );
            kernels.extend([1, 4].map(|keys| AttnKernel::Decode {
                keys,
                together: false,
            }));
            if a.batch <= attention::DECODE_MAX_TOGETHER {
                kernels.extend([1, 4].map(|keys| AttnKernel::Decode {
                    keys,
                    together: true,
                }));
            }
        }
    }
    let mut results: Vec<Vec<f32>> = Vec::new();
    for k in kernels {
        a.kernel = k;
        let mut g = gpu.graph();
        let o = attention::attention(&mut g, a).unwrap();
        let h = g.read(&o);
        let r = g.submit().unwrap().f32(h);
        if let Some(first) = results.first() {
            assert_close(
                &format!("attention kernel {k:?} vs scalar"),
                &r,
                first,
                1e-5,
            );
        }
        results.push(r);
    }
    if gpu.caps.subgroup.is_some() && a.head_dim.is_multiple_of(4) {
        kv_in_one_tensor(a, &results[0]);
    }
    results.swap_remove(0)
}

/// Runs the subgroup and decoding kernels on `a` with K and V moved into one tensor, rows [k | v], 4
/// elements into its buffer, as a fused QKV projection holds them: on CPU adapters the kernel
/// then reads them from a texture copy (a queue copy where the rows are 256-byte multiples,
/// else pack_x.wgsl), which this checks ran. `want` is the scalar kernel's result. (K and V
/// views of one tensor already, as fused QKV tests hold them, run that way in the loop above.)
fn kv_in_one_tensor(a: &Attention, want: &[f32]) {
    let gpu = gpu();
    let (k, v) = (a.k, a.v);
    let w = a.heads * a.head_dim;
    if !(k.off == 0 && v.off == 0 && k.ld == w && v.ld == w && k.bs == a.nk * w && v.bs == a.nk * w)
    {
        return; // already views of a fused tensor
    }
    let mut g = gpu.graph();
    let (hk, hv) = (g.read(k.t), g.read(v.t));
    let out = g.submit().unwrap();
    let (kh, vh) = (out.f32(hk), out.f32(hv));
    let rows = a.batch * a.nk;
    let mut kv = vec![0.0f32; 4];
    for r in 0..rows {
        kv.extend_from_slice(&kh[r * w..(r + 1) * w]);
        kv.extend_from_slice(&vh[r * w..(r + 1) * w]);
    }
    let buf = gpu.upload_f32("kv", &kv, &[kv.len()]).unwrap();
    let kvt = buf.offset_view(4, &[rows, 2 * w]);
    let queue_copy = (8 * w).is_multiple_of(256) && !gpu.overrides.mm_pack_x;
    let k = View {
        t: &kvt,
        off: 0,
        ld: 2 * w,
        bs: a.nk * 2 * w,
    };
    let v = View {
        t: &kvt,
        off: w,
        ld: 2 * w,
        bs: a.nk * 2 * w,
    };
    let texture = gpu.kernel_device() == wgpu::DeviceType::Cpu
        && gpu.caps.storage_texture
        && !gpu.overrides.attn_no_tex;
    let mut kernels: Vec<AttnKernel> = [(1, 1), (4, 1), (2, 4)]
        .map(|(queries, keys)| AttnKernel::SubgroupTile { queries, keys })
        .into();
    kernels.push(AttnKernel::Decode {
        keys: 1,
        together: false,
    });
    if a.batch <= attention::DECODE_MAX_TOGETHER {
        kernels.push(AttnKernel::Decode {
            keys: 2,
            together: true,
        });
    }
    for kernel in kernels {
        let a = Attention { k, v, kernel, ..*a };
        let mut g = gpu.graph();
        let o = attention::attention(&mut g, &a).unwrap();
        // Sequences decoded together (beams) copy sequence 0's rows and each other one's past
        // the shared prefix, by the queue only (else they read K and V from their buffers).
        let together = kernel
            == (AttnKernel::Decode {
                keys: 2,
                together: true,
            });
        let want_counts = match (texture, together, queue_copy) {
            (false, ..) | (true, true, false) => (0, 1),
            (true, true, true) => (1 + (a.batch - 1) * (a.shared_keys < a.nk) as usize, 1),
            (true, false, true) => (1, 1),
            (true, false, false) => (0, 2),
        };
        assert_eq!(
            (g.copy_count(), g.dispatch_count()),
            want_counts,
            "{kernel:?}: K and V copied into a texture ({} floats per row)",
            2 * w
        );
        let h = g.read(&o);
        let got = g.submit().unwrap().f32(h);
        assert_close(
            &format!(
                "attention, K and V in one tensor of rows {}, kernel {:?}",
                2 * w,
                a.kernel
            ),
            &got,
            want,
            1e-5,
        );
    }
}

#[test]
fn attention_plain_causal_masks_and_batches() {
    let gpu = gpu();
    let (b, nq, nk, heads, d) = (2, 17, 33, 3, 20);
    let w = heads * d;
    let q = rand_vec(b * nq * w, 1);
    let k = rand_vec(b * nk * w, 2);
    let v = rand_vec(b * nk * w, 3);
    let (qt, kt, vt) = (
        gpu.upload_f32("q", &q, &[b, nq, w]).unwrap(),
        gpu.upload_f32("k", &k, &[b, nk, w]).unwrap(),
        gpu.upload_f32("v", &v, &[b, nk, w]).unwrap(),
    );
    let scale = 1.0 / (d as f32).sqrt();
    let add: Vec<f32> = rand_vec(nq * nk, 4)
        .iter()
        .map(|&r| if r > 0.6 { -10000.0 } else { r })
        .collect();
    let keep: Vec<u32> = rand_vec(nq * nk, 5)
        .iter()
        .enumerate()
        .map(|(i, &r)| (i % nk == 0 || r > -0.3) as u32)
        .collect();
    let key_keep: Vec<u32> = (0..b * nk).map(|j| (j % 7 != 3) as u32).collect();
    let addt = gpu.upload_f32("add", &add, &[nq, nk]).unwrap();
    let keept = gpu.upload_u32("keep", &keep, &[nq, nk]).unwrap();
    let kkt = gpu.upload_u32("kk", &key_keep, &[b, nk]).unwrap();
    type Case<'a> = (&'a str, Option<i32>, Option<Mask<'a>>, bool);
    let cases: Vec<Case> = vec![
        ("plain", None, None, false),
        ("causal offset 16", Some(16), None, false),
        (
            "additive",
            None,
            Some(Mask::Additive {
                t: &addt,
                ld: nk,
                bs: 0,
            }),
            false,
        ),
        (
            "keep + key padding + causal",
            Some(20),
            Some(Mask::Keep {
                t: &keept,
                ld: nk,
                bs: 0,
            }),
            true,
        ),
    ];
    for (name, causal, mask, pad) in cases {
        let mut a = Attention::new(&qt, &kt, &vt, b, heads, scale);
        a.causal = causal;
        a.mask = mask;
        a.key_keep = pad.then_some((&kkt, nk));
        let got = run_attention(&mut a);
        let mut want = Vec::new();
        for bi in 0..b {
            let mk = reference::AttnMasking {
                causal: causal.map(|c| c as i64),
                additive: matches!(mask, Some(Mask::Additive { .. })).then_some(&add[..]),
                keep: matches!(mask, Some(Mask::Keep { .. })).then_some(&keep[..]),
                key_keep: pad.then_some(&key_keep[bi * nk..(bi + 1) * nk]),
                bias: None,
            };
            want.extend(reference::attention(
                &q[bi * nq * w..][..nq * w],
                &k[bi * nk * w..][..nk * w],
                &v[bi * nk * w..][..nk * w],
                nq,
                nk,
                heads,
                d,
                scale as f64,
                &mk,
            ));
        }
        assert_close(&format!("attention {name}"), &got, &want, 1e-5);
    }
}

#[test]
fn attention_over_several_query_workgroups() {
    // 300 queries span several workgroups at every queries-per-lane setting (64, 128, 256 per
    // workgroup), so the subgroup-uniform causal key bound and the slot indexing are exercised;
    // 1 and 5 queries (decoding) run in one-subgroup workgroups.
    let gpu = gpu();
    for (nq, nk, heads, d, causal) in [
        (300usize, 300usize, 2usize, 8usize, Some(0)),
        (150, 37, 3, 36, None),
        (70, 90, 1, 64, Some(20)),
        (1, 90, 2, 64, Some(89)),
        (5, 40, 3, 16, Some(35)),
    ] {
        let w = heads * d;
        let (q, k, v) = (
            rand_vec(nq * w, 31),
            rand_vec(nk * w, 32),
            rand_vec(nk * w, 33),
        );
        let (qt, kt, vt) = (
            gpu.upload_f32("q", &q, &[1, nq, w]).unwrap(),
            gpu.upload_f32("k", &k, &[1, nk, w]).unwrap(),
            gpu.upload_f32("v", &v, &[1, nk, w]).unwrap(),
        );
        let mut a = Attention::new(&qt, &kt, &vt, 1, heads, 0.3);
        a.causal = causal;
        let got = run_attention(&mut a);
        let mk = reference::AttnMasking {
            causal: causal.map(|c| c as i64),
            additive: None,
            keep: None,
            key_keep: None,
            bias: None,
        };
        let want = reference::attention(&q, &k, &v, nq, nk, heads, d, 0.3, &mk);
        assert_close(
            &format!("attention nq {nq} nk {nk} d {d}"),
            &got,
            &want,
            1e-5,
        );
    }
}

#[test]
fn attention_reads_a_fused_qkv_projection_in_place() {
    // (B, N, 3·H·d) rows [q | k | v], as a fused QKV matmul or GPT-2 c_attn writes them. On CPU
    // adapters the subgroup kernel reads Q, K and V from one texture copy of these rows: two
    // sequences place each one's rows apart, and 16 heads of 64 make rows 12 KiB long, which the
    // scratch texture pads (gpu/scratch.rs).
    let gpu = gpu();
    for (b, n, heads, d, causal) in [
        (1usize, 23usize, 4usize, 16usize, Some(0)),
        (2, 37, 16, 64, None),
        (2, 19, 3, 20, Some(0)),
    ] {
        let w = heads * d;
        let qkv = rand_vec(b * n * 3 * w, 11);
        let t = gpu.upload_f32("qkv", &qkv, &[b * n, 3 * w]).unwrap();
        let mut a = Attention::fused_qkv(&t, b, n, heads, d, 0.7);
        a.causal = causal;
        let got = run_attention(&mut a);
        let mk = reference::AttnMasking {
            causal: causal.map(|c| c as i64),
            additive: None,
            keep: None,
            key_keep: None,
            bias: None,
        };
        let mut want = Vec::new();
        for bi in 0..b {
            let split = |o: usize| -> Vec<f32> {
                (0..n)
                    .flat_map(|i| qkv[(bi * n + i) * 3 * w + o..][..w].to_vec())
                    .collect()
            };
            want.extend(reference::attention(
                &split(0),
                &split(w),
                &split(2 * w),
                n,
                n,
                heads,
                d,
                0.7,
                &mk,
            ));
        }
        assert_close(
            &format!("attention on fused qkv, {b} x {n} rows of {heads} heads of {d}"),
            &got,
            &want,
            1e-5,
        );
    }
}

#[test]
fn attention_reads_a_shared_prefix_from_the_first_sequence() {
    // Beams store their common prefix once: keys below `shared` come from sequence 0, and the
    // other sequences' prefix rows are NaN, so reading one fails. 1 query (decoding) and 6.
    // Each sequence drops other keys (key padding), inside the prefix too, so a kernel that
    // scores the prefix once for all sequences must still mask each one by its own row.
    let gpu = gpu();
    for (nq, d) in [(1usize, 64usize), (6, 20)] {
        let (b, nk, shared, heads) = (3, 41, 30, 2);
        let w = heads * d;
        let q = rand_vec(b * nq * w, 41);
        let (mut k, mut v) = (rand_vec(b * nk * w, 42), rand_vec(b * nk * w, 43));
        for bi in 1..b {
            k[bi * nk * w..][..shared * w].fill(f32::NAN);
            v[bi * nk * w..][..shared * w].fill(f32::NAN);
        }
        let (qt, kt, vt) = (
            gpu.upload_f32("q", &q, &[b, nq, w]).unwrap(),
            gpu.upload_f32("k", &k, &[b, nk, w]).unwrap(),
            gpu.upload_f32("v", &v, &[b, nk, w]).unwrap(),
        );
        let key_keep: Vec<u32> = (0..b * nk)
            .map(|j| (j % nk % (3 + j / nk) != 1) as u32)
            .collect();
        let kkt = gpu.upload_u32("kk", &key_keep, &[b, nk]).unwrap();
        let mut a = Attention::new(&qt, &kt, &vt, b, heads, 0.2);
        a.causal = Some((nk - nq) as i32);
        a.shared_keys = shared;
        a.key_keep = Some((&kkt, nk));
        let got = run_attention(&mut a);
        let mut want = Vec::new();
        for bi in 0..b {
            let own = |x: &[f32]| -> Vec<f32> {
                [
                    &x[..shared * w],
                    &x[bi * nk * w + shared * w..(bi + 1) * nk * w],
                ]
                .concat()
            };
            let mk = reference::AttnMasking {
                causal: Some((nk - nq) as i64),
                additive: None,
                keep: None,
                key_keep: Some(&key_keep[bi * nk..(bi + 1) * nk]),
                bias: None,
            };
            want.extend(reference::attention(
                &q[bi * nq * w..][..nq * w],
                &own(&k),
                &own(&v),
                nq,
                nk,
                heads,
                d,
                0.2,
                &mk,
            ));
        }
        assert_close(
            &format!("attention with a shared prefix, {nq} queries"),
            &got,
            &want,
            1e-5,
        );
    }
}

#[test]
fn attention_with_t5_relative_bias() {
    for d in [14, 16] {
        t5_bias_case(d);
    }
}

fn t5_bias_case(d: usize) {
    let gpu = gpu();
    let (n, heads, buckets) = (19, 4, 32);
    let w = heads * d;
    let (q, k, v) = (
        rand_vec(n * w, 21),
        rand_vec(n * w, 22),
        rand_vec(n * w, 23),
    );
    let table = rand_vec(buckets * heads, 24);
    let rel = RelBias::t5(&gpu, &table, buckets, heads, 128, n, n, true).unwrap();
    let (qt, kt, vt) = (
        gpu.upload_f32("q", &q, &[1, n, w]).unwrap(),
        gpu.upload_f32("k", &k, &[1, n, w]).unwrap(),
        gpu.upload_f32("v", &v, &[1, n, w]).unwrap(),
    );
    let mut a = Attention::new(&qt, &kt, &vt, 1, heads, 1.0);
    a.rel = Some(&rel);
    let got = run_attention(&mut a);
    let bias = |h: usize, i: usize, j: usize| {
        table[attention::t5_bucket(j as i64 - i as i64, buckets, 128, true) * heads + h]
    };
    let mk = reference::AttnMasking {
        causal: None,
        additive: None,
        keep: None,
        key_keep: None,
        bias: Some(&bias),
    };
    assert_close(
        "attention + T5 bias",
        &got,
        &reference::attention(&q, &k, &v, n, n, heads, d, 1.0, &mk),
        1e-5,
    );
}

#[test]
fn embedding_gather_and_id_range_check() {
    let gpu = gpu();
    // d = 21: the f32 kernel; d = 24 with 4-aligned windows: the vec4 kernel.
    #[allow(clippy::single_range_in_vec_init)] // a list of one window
    for (d, windows) in [(21usize, vec![4..13]), (24, vec![4..16, 5..13, 0..24])] {
        let vocab = 37;
        let table = rand_vec(vocab * d, 31);
        let ids: Vec<u32> = vec![0, 36, 5, 5, 17];
        embed::check_ids(&ids, vocab, "ids").unwrap();
        let tt = gpu.upload_f32("t", &table, &[vocab, d]).unwrap();
        let it = gpu.upload_u32("ids", &ids, &[ids.len()]).unwrap();
        let mut g = gpu.graph();
        let y = embed::gather(&mut g, &tt, &it).unwrap();
        let h = g.read(&y);
        let got = g.submit().unwrap().f32(h);
        let want: Vec<f32> = ids
            .iter()
            .flat_map(|&i| table[i as usize * d..(i as usize + 1) * d].to_vec())
            .collect();
        assert_eq!(got, want, "gather, d = {d}");
        // A window of columns: those follow the ids, the rest of `out` keeps its values.
        for w in windows {
            let base = rand_vec(ids.len() * d, 32);
            let out = gpu.upload_f32("out", &base, &[ids.len(), d]).unwrap();
            let mut g = gpu.graph();
            embed::gather_window_into(&mut g, &tt, &it, &out, w.clone()).unwrap();
            let h = g.read(&out);
            let got = g.submit().unwrap().f32(h);
            let mut want = base.clone();
            for (r, &i) in ids.iter().enumerate() {
                want[r * d + w.start..r * d + w.end]
                    .copy_from_slice(&table[i as usize * d + w.start..i as usize * d + w.end]);
            }
            assert_eq!(got, want, "window {w:?} of d = {d}");
        }
        let out = gpu.alloc(&[ids.len(), d], DType::F32).unwrap();
        let mut g = gpu.graph();
        assert!(
            embed::gather_window_into(&mut g, &tt, &it, &out, 4..d + 1).is_err(),
            "a window past the row is refused"
        );
    }
    let err = embed::check_ids(&[1, 37], 37, "latent ids").unwrap_err();
    assert!(
        matches!(err, Error::Input(_)) && err.to_string().contains("37"),
        "{err}"
    );
}

#[test]
fn elementwise_and_copies() {
    let gpu = gpu();
    let (r, c) = (13, 11);
    let a = rand_vec(r * c, 41);
    let row = rand_vec(c, 42);
    let at = gpu.upload_f32("a", &a, &[r, c]).unwrap();
    let rt = gpu.upload_f32("row", &row, &[c]).unwrap();
    let mut g = gpu.graph();
    let sum = elementwise::add(&mut g, &at, &rt).unwrap();
    let sc = elementwise::scale(&mut g, &at, 0.125).unwrap();
    let sl = elementwise::slice_rows(&mut g, &at, 3, 5).unwrap();
    let cat = elementwise::concat_rows(&mut g, &[&sl, &at]).unwrap();
    let x4 = at.reshape(&[1, r, c, 1]).unwrap();
    let perm = elementwise::permute4(&mut g, &x4, [0, 2, 1, 3]).unwrap();
    let hs: Vec<_> = [&sum, &sc, &sl, &cat, &perm]
        .iter()
        .map(|t| g.read(t))
        .collect();
    let out = g.submit().unwrap();
    let want_sum: Vec<f32> = a.iter().enumerate().map(|(i, v)| v + row[i % c]).collect();
    assert_eq!(out.f32(hs[0]), want_sum);
    assert_eq!(
        out.f32(hs[1]),
        a.iter().map(|v| v * 0.125).collect::<Vec<_>>()
    );
    assert_eq!(out.f32(hs[2]), a[3 * c..8 * c].to_vec());
    assert_eq!(out.f32(hs[3]), [&a[3 * c..8 * c], &a[..]].concat());
    let want_t: Vec<f32> = (0..c)
        .flat_map(|j| (0..r).map(move |i| (i, j)))
        .map(|(i, j)| a[i * c + j])
        .collect();
    assert_eq!(out.f32(hs[4]), want_t);
    assert!(elementwise::add(
        &mut gpu.graph(),
        &at,
        &gpu.upload_f32("bad", &[1.0; 3], &[3]).unwrap()
    )
    .is_err());
}

#[test]
fn queue_buffer_copies_run_in_order_and_refuse_bad_ones() {
    // A copy of 37 floats from a view at float 5 into a view at float 3 of a NaN-poisoned
    // buffer, between a kernel that writes the source and one that reads the copy: the rest of
    // the target stays as it was, and the second kernel sees the copied values.
    let gpu = gpu();
    let a = rand_vec(50, 91);
    let at = gpu.upload_f32("a", &a, &[50]).unwrap();
    let dst = gpu.upload_f32("dst", &[f32::NAN; 44], &[44]).unwrap();
    let mut g = gpu.graph();
    let src = elementwise::scale(&mut g, &at, 2.0).unwrap();
    g.copy_buffer(&src.offset_view(5, &[37]), &dst.offset_view(3, &[37]), 37)
        .unwrap();
    let back = elementwise::scale(&mut g, &dst, 0.5).unwrap();
    let (hd, hb) = (g.read(&dst), g.read(&back));
    let out = g.submit().unwrap();
    let (d, b) = (out.f32(hd), out.f32(hb));
    assert!(
        d[..3].iter().chain(&d[40..]).all(|v| v.is_nan()),
        "outside the copy: {d:?}"
    );
    assert_eq!(
        d[3..40],
        a[5..42].iter().map(|v| v * 2.0).collect::<Vec<_>>()[..]
    );
    assert_eq!(b[3..40], a[5..42]);
    // Past the end, within one buffer, across dtypes: refused, and the graph with them.
    let ids = gpu.upload_u32("ids", &[1; 8], &[8]).unwrap();
    for bad in [
        (&at, &dst, 45),
        (&at, &at.offset_view(10, &[10]), 4),
        (&ids, &dst, 4),
    ] {
        let mut g = gpu.graph();
        let err = g.copy_buffer(bad.0, bad.1, bad.2).unwrap_err();
        assert!(err.to_string().contains("buffer copy"), "{err}");
        assert!(g.submit().is_err());
    }
}

#[test]
fn im2col_and_pixel_shuffle_match_reference() {
    let gpu = gpu();
    let (b, c, h, w, p) = (2, 3, 48, 32, 16);
    let img = rand_vec(b * c * h * w, 51);
    let it = gpu.upload_f32("img", &img, &[b, c, h, w]).unwrap();
    let (gh, gw, r, oc) = (3, 2, 4, 3);
    let toks = rand_vec(b * gh * gw * oc * r * r, 52);
    let tt = gpu
        .upload_f32("tok", &toks, &[b, gh * gw, oc * r * r])
        .unwrap();
    let mut g = gpu.graph();
    let cols = patch::im2col(&mut g, &it, p).unwrap();
    let img2 = patch::pixel_shuffle(&mut g, &tt, b, oc, gh, gw, r).unwrap();
    let (h1, h2) = (g.read(&cols), g.read(&img2));
    let out = g.submit().unwrap();
    assert_eq!(cols.shape, vec![b * (h / p) * (w / p), c * p * p]);
    assert_eq!(out.f32(h1), reference::im2col(&img, b, c, h, w, p));
    assert_eq!(
        out.f32(h2),
        reference::pixel_shuffle(&toks, b, oc, gh, gw, r)
    );
    assert!(patch::im2col(
        &mut gpu.graph(),
        &gpu.upload_f32("odd", &[0.0; 3 * 17 * 16], &[1, 3, 17, 16])
            .unwrap(),
        16
    )
    .is_err());
}

#[test]
fn vq_nearest_code_with_ties_takes_the_first_index() {
    let gpu = gpu();
    let (m, d, c) = (19, 32, 128);
    let z = rand_vec(m * d, 61);
    let mut e: Vec<f32> = rand_vec(c * d, 62).iter().map(|v| v * 0.3).collect();
    // Code 90 duplicates code 7, and row 0 of z sits exactly on it: the tie must give 7.
    let code7 = e[7 * d..8 * d].to_vec();
    e[90 * d..91 * d].copy_from_slice(&code7);
    let mut z = z;
    z[..d].copy_from_slice(&code7);
    let zt = gpu.upload_f32("z", &z, &[m, d]).unwrap();
    let et = gpu.upload_f32("e", &e, &[c, d]).unwrap();
    let mut g = gpu.graph();
    let out = vq::nearest(&mut g, &zt, &et, true).unwrap();
    let (hi, hd, hc) = (
        g.read(&out.ids),
        g.read(out.dist.as_ref().unwrap()),
        g.read(&out.codes),
    );
    let res = g.submit().unwrap();
    let (want_ids, want_dist) = reference::vq(&z, &e, d);
    let ids = res.u32(hi);
    assert_eq!(ids, want_ids);
    assert_eq!(ids[0], 7);
    // Distances are differences of O(10) sums: compare against the scale of the terms.
    let scale = z.iter().chain(&e).map(|v| v * v).sum::<f32>() / m as f32;
    let dist = res.f32(hd);
    let worst = dist
        .iter()
        .zip(&want_dist)
        .map(|(a, b)| ((a - b) as f64).abs())
        .fold(0.0, f64::max)
        / scale as f64;
    assert!(
        worst < 1e-5,
        "vq distances off by {worst:.3e} of the term scale"
    );
    let codes = res.f32(hc);
    for (i, &id) in ids.iter().enumerate() {
        assert_eq!(
            &codes[i * d..(i + 1) * d],
            &e[id as usize * d..(id as usize + 1) * d]
        );
    }
}

#[test]
fn oversized_tensors_are_refused_with_a_clear_error() {
    let gpu = gpu();
    let limit = gpu.max_binding();
    let rows = (limit / 4 / 1024 + 1) as usize;
    let err = gpu.alloc(&[rows, 1024], DType::F32).unwrap_err();
    assert!(matches!(err, Error::TooLarge { .. }), "{err}");
    assert!(err.to_string().contains(&limit.to_string()), "{err}");
    let err = matmul::PackedWeight::new(&gpu, "w", &[0.0; 6], 2, 4, WeightLayout::OutIn, None)
        .unwrap_err();
    assert!(matches!(err, Error::Shape(_)), "{err}");
}

#[test]
fn texture_weights_in_every_block_arrangement_match_the_reference() {
    // Texture weights lie in blocks of 16 texel columns, 2^shift blocks per texture row; the
    // loader widens the shift only for weights past the adapter's texture height, so the
    // wider arrangements are forced here. 150 columns are 38 f32 texels (three blocks, the
    // last partial), 365 are 46 f16 texels.
    let gpu = gpu();
    if !gpu.caps.storage_texture {
        eprintln!("skipped: the adapter has no read-only storage textures");
        return;
    }
    for &(m, k, n, f16) in &[
        (20, 37, 150, false),
        (5, 37, 150, false),
        (20, 44, 365, true),
        (3, 44, 365, true),
    ] {
        let x = rand_vec(m * k, 71);
        let w = rand_vec(k * n, 72);
        let b = rand_vec(n, 73);
        let wr: Vec<f32> = if f16 {
            w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect()
        } else {
            w.clone()
        };
        let want = reference::matmul(
            &x,
            &wr,
            Some(&b),
            None,
            m,
            k,
            n,
            WeightLayout::OutIn,
            Act::None,
        );
        let xt = gpu.upload_f32("x", &x, &[m, k]).unwrap();
        // f32 weights also at four column groups per lane (Auto takes two at 150 columns).
        let forced = match (f16, gpu.caps.subgroup.is_some()) {
            (false, true) => vec![Variant::Auto, Variant::Subgroup4],
            // f16: 8 columns per lane (matmul_sg_h8) and whichever Auto takes.
            (true, true) => vec![Variant::Auto, Variant::Subgroup2],
            _ => vec![Variant::Auto],
        };
        for shift in 0..3 {
            let pw = PackedWeight::new_texture_shifted(
                &gpu,
                "w",
                &w,
                k,
                n,
                WeightLayout::OutIn,
                Some(&b),
                f16,
                shift,
            )
            .unwrap();
            for &v in &forced {
                let mut g = gpu.graph();
                let y = matmul::matmul_variant(&mut g, &xt, &pw, Epilogue::default(), v).unwrap();
                let h = g.read(&y);
                let got = g.submit().unwrap().f32(h);
                assert_close(
                    &format!("texture matmul {m}x{k}x{n} f16={f16} shift {shift} {v:?}"),
                    &got,
                    &want,
                    1e-5,
                );
            }
        }
    }
    // 2^12 blocks side by side are 262144 texels wide: past any adapter's limit, refused.
    let err = PackedWeight::new_texture_shifted(
        &gpu,
        "w",
        &rand_vec(8 * 16, 1),
        8,
        16,
        WeightLayout::OutIn,
        None,
        false,
        12,
    )
    .unwrap_err();
    assert!(matches!(err, Error::TooLarge { .. }), "{err}");
}

#[test]
fn f16_weight_matmul_widens_exactly_and_stays_near_f32() {
    let gpu = gpu();
    // On CPU adapters N = 200 and 1030 (Np % 8 == 0, Np % 16 != 0) run the 8-columns-per-lane
    // f16 kernel (matmul_sg_h8), N = 29, 30, 61, 64 and 365 (Np % 16 == 0; 365: 46 texels, six texture blocks of 8) the 16-column one
    // (matmul_sg_h16), at row tiles of 8 to 40 rows. Weights with Np % 16 == 0 also run from a
    // texture (matmul_sg_h8 or matmul_sg_h16, matmul_sg_h8 for Subgroup2, and matmul_tex for the
    // portable variants); K = 37 leaves a partial k step. Even N adds a
    // residual; N % 4 == 0 stores whole vec4s.
    let ov = gpu.overrides;
    let textures = gpu.kernel_device() == wgpu::DeviceType::Cpu
        && gpu.caps.storage_texture
        && !(ov.mm_no_tex || ov.mm_no_h8 || ov.mm_no_h16);
    for &(m, k, n) in &[
        (1, 40, 12),
        (37, 96, 50),
        (197, 64, 30),
        (45, 52, 29),
        (70, 36, 200),
        (20, 12, 1030),
        (45, 52, 61),
        (130, 36, 365),
        (9, 20, 64),
        (45, 37, 64),
    ] {
        let x = rand_vec(m * k, 91);
        let w = rand_vec(k * n, 92);
        let b = rand_vec(n, 93);
        let r = rand_vec(m * n, 94);
        let w16: Vec<f32> = w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect();
        let xt = gpu.upload_f32("x", &x, &[m, k]).unwrap();
        let rt = gpu.upload_f32("r", &r, &[m, n]).unwrap();
        let tex_fits = n.div_ceil(4) % 4 == 0;
        let pw = PackedWeight::new_as(&gpu, "w16", &w, k, n, WeightLayout::InOut, Some(&b), true)
            .unwrap();
        assert_eq!(
            pw.buffer().is_none(),
            textures && tex_fits,
            "{k}x{n} weight held as a texture"
        );
        let res = (n % 2 == 0).then_some(&r[..]);
        let mut stores = vec![PackedWeight::new_in(
            &gpu,
            "w16",
            &w,
            k,
            n,
            WeightLayout::InOut,
            Some(&b),
            true,
            false,
        )
        .unwrap()];
        if tex_fits && gpu.caps.storage_texture {
            stores.push(
                PackedWeight::new_in(
                    &gpu,
                    "w16",
                    &w,
                    k,
                    n,
                    WeightLayout::InOut,
                    Some(&b),
                    true,
                    true,
                )
                .unwrap(),
            );
        }
        for pw in &stores {
            for v in variants() {
                if matches!(v, Variant::Tiled(_) | Variant::SplitK(_)) && pw.buffer().is_none() {
                    continue;
                }
                if matches!(v, Variant::Subgroup4) {
                    let err =
                        matmul::matmul_variant(&mut gpu.graph(), &xt, pw, Epilogue::default(), v)
                            .unwrap_err();
                    assert!(
                        err.to_string().contains("f32 weights from a texture"),
                        "f16: {err}"
                    );
                    continue;
                }
                let mut g = gpu.graph();
                let y = matmul::matmul_variant(
                    &mut g,
                    &xt,
                    pw,
                    Epilogue {
                        act: Some(Act::Gelu),
                        residual: res.map(|_| &rt),
                    },
                    v,
                )
                .unwrap();
                let h = g.read(&y);
                let got = g.submit().unwrap().f32(h);
                // Against the f16-rounded weights: only f32 accumulation differs.
                let what = format!(
                    "f16 matmul {m}x{k}x{n} {v:?} texture {}",
                    pw.buffer().is_none()
                );
                assert_close(
                    &what,
                    &got,
                    &reference::matmul(
                        &x,
                        &w16,
                        Some(&b),
                        res,
                        m,
                        k,
                        n,
                        WeightLayout::InOut,
                        Act::Gelu,
                    ),
                    1e-5,
                );
                assert_close(
                    "f16 vs f32 weights",
                    &got,
                    &reference::matmul(
                        &x,
                        &w,
                        Some(&b),
                        res,
                        m,
                        k,
                        n,
                        WeightLayout::InOut,
                        Act::Gelu,
                    ),
                    1e-2,
                );
            }
        }
    }
    // A texture weight is f16 with Np % 16 == 0, and holds one matrix.
    let err = PackedWeight::new_in(
        &gpu,
        "w",
        &rand_vec(8 * 12, 1),
        8,
        12,
        WeightLayout::InOut,
        None,
        true,
        true,
    )
    .unwrap_err();
    assert!(matches!(err, Error::Shape(_)), "{err}");
    let xt = gpu
        .upload_f32("x", &rand_vec(2 * 3 * 8, 2), &[6, 8])
        .unwrap();
    // A portable row tile outside 1..=8 is refused whichever way the weight is held.
    for texture in [false, gpu.caps.storage_texture] {
        let pw = PackedWeight::new_in(
            &gpu,
            "w",
            &rand_vec(8 * 16, 1),
            8,
            16,
            WeightLayout::InOut,
            None,
            true,
            texture,
        )
        .unwrap();
        let err = matmul::matmul_variant(
            &mut gpu.graph(),
            &xt,
            &pw,
            Epilogue::default(),
            Variant::Portable(9),
        )
        .unwrap_err();
        assert!(matches!(err, Error::Shape(_)), "{err}");
        for v in [Variant::Tiled(3), Variant::SplitK(0), Variant::SplitK(17)] {
            let err = matmul::matmul_variant(&mut gpu.graph(), &xt, &pw, Epilogue::default(), v)
                .unwrap_err();
            assert!(matches!(err, Error::Shape(_)), "{v:?}: {err}");
        }
        if texture {
            for v in [Variant::Tiled(4), Variant::SplitK(4)] {
                let err =
                    matmul::matmul_variant(&mut gpu.graph(), &xt, &pw, Epilogue::default(), v)
                        .unwrap_err();
                assert!(err.to_string().contains("buffer"), "{v:?}: {err}");
            }
        }
    }
    if !gpu.caps.storage_texture {
        return; // the adapter holds no texture weights
    }
    let pw = PackedWeight::new_in(
        &gpu,
        "w",
        &rand_vec(8 * 16, 1),
        8,
        16,
        WeightLayout::InOut,
        None,
        true,
        true,
    )
    .unwrap();
    let y = gpu.alloc(&[6, 16], DType::F32).unwrap();
    let mut g = gpu.graph();
    let err = matmul::record(
        &mut g,
        &MatmulArgs {
            x: &xt,
            w: &pw,
            y: &y,
            m: 3,
            batch: 2,
            ldx: 8,
            ldy: 16,
            sx: 24,
            sb: 128,
            sy: 48,
            ldr: 0,
            sr: 0,
            epi: Epilogue::default(),
            variant: Variant::Auto,
        },
    )
    .unwrap_err();
    assert!(matches!(err, Error::Shape(_)), "{err}");
}

#[test]
fn profiled_submission_times_every_dispatch_and_returns_the_same_outputs() {
    let gpu = gpu();
    let x = rand_vec(33 * 40, 101);
    let xt = gpu.upload_f32("x", &x, &[33, 40]).unwrap();
    let w = PackedWeight::new(
        &gpu,
        "w",
        &rand_vec(40 * 24, 102),
        40,
        24,
        WeightLayout::OutIn,
        None,
    )
    .unwrap();
    let record = |g: &mut moto::Graph| {
        let y = matmul::matmul(g, &xt, &w, Epilogue::default()).unwrap();
        softmax::softmax(g, &y).unwrap()
    };
    let mut g = gpu.graph();
    let y = record(&mut g);
    let h = g.read(&y);
    let plain = g.submit().unwrap().f32(h);
    let mut g = gpu.graph();
    let y = record(&mut g);
    let h = g.read(&y);
    let n = g.dispatch_count();
    let (out, times) = g.submit_profiled().unwrap();
    assert_eq!(out.f32(h), plain);
    assert_eq!(times.len(), n);
    // CPU adapters copy X into a scratch texture first (pack_x; see gpu/scratch.rs).
    // The rows past the last whole row tile may run apart (a second matmul dispatch).
    let labels: Vec<&str> = times
        .iter()
        .map(|t| t.label)
        .filter(|&l| l != "pack_x")
        .collect();
    let (last, matmuls) = labels.split_last().unwrap();
    assert!(
        *last == "softmax"
            && (1..=2).contains(&matmuls.len())
            && matmuls.iter().all(|l| l.starts_with("matmul")),
        "{times:?}"
    );
    assert!(times.iter().all(|t| t.ms >= 0.0 && t.ms.is_finite()));
}

#[allow(clippy::too_many_arguments)]
fn run_beam(
    rows: usize,
    c: usize,
    k: usize,
    hist_len: usize,
    pos: usize,
    logits: &[f32],
    scores: &[f32],
    hist: &[u32],
    pick: beam::Pick,
) -> (Vec<f32>, Vec<u32>, Vec<u32>, Vec<u32>) {
    let gpu = gpu();
    let lt = gpu.upload_f32("logits", logits, &[rows, c]).unwrap();
    let st = gpu.upload_f32("scores", scores, &[rows]).unwrap();
    let ht = gpu.upload_u32("hist", hist, &[rows, hist_len]).unwrap();
    let mut g = gpu.graph();
    let b = beam::select(&mut g, &lt, &st, &ht, pos, k, pick).unwrap();
    let h = [g.read(&b.hist), g.read(&b.tok), g.read(&b.parent)];
    let hs = g.read(&b.scores);
    let out = g.submit().unwrap();
    (out.f32(hs), out.u32(h[0]), out.u32(h[1]), out.u32(h[2]))
}

#[test]
fn beam_select_matches_the_reference_top_k_with_histories() {
    for &(rows, c, k, seed) in &[(1, 37, 5, 1), (3, 50, 3, 2), (7, 129, 7, 3), (2, 5, 10, 4)] {
        let hist_len = 6;
        let pos = 4;
        let logits: Vec<f32> = rand_vec(rows * c, seed).iter().map(|v| v * 6.0).collect();
        let scores: Vec<f32> = rand_vec(rows, seed + 10).iter().map(|v| v - 3.0).collect();
        let hist: Vec<u32> = (0..rows * hist_len).map(|i| (i * 7 % c) as u32).collect();
        let (sc, hs, tok, par) = run_beam(
            rows,
            c,
            k,
            hist_len,
            pos,
            &logits,
            &scores,
            &hist,
            beam::Pick::Best,
        );
        let want = reference::top_candidates(&reference::beam_candidates(&logits, &scores, c), k);
        for (b, &(i, v)) in want.iter().enumerate() {
            assert_eq!(
                (tok[b] as usize, par[b] as usize),
                (i % c, i / c),
                "beam {b} of rows {rows} C {c}"
            );
            assert!(
                (sc[b] - v).abs() <= 1e-5 * v.abs().max(1.0),
                "score {} vs {v}",
                sc[b]
            );
            let mut h = hist[(i / c) * hist_len..(i / c + 1) * hist_len].to_vec();
            h[pos] = (i % c) as u32;
            assert_eq!(&hs[b * hist_len..(b + 1) * hist_len], &h[..]);
        }
    }
    // Ties: equal logits keep the lowest flat index first.
    let (_, _, tok, par) = run_beam(
        2,
        4,
        5,
        1,
        0,
        &[1.0; 8],
        &[0.0, 0.0],
        &[0, 0],
        beam::Pick::Best,
    );
    assert_eq!((tok, par), (vec![0, 1, 2, 3, 0], vec![0, 0, 0, 0, 1]));
}

#[test]
fn beam_sampling_draws_from_the_filtered_distribution() {
    let (rows, c, k) = (3, 40, 6);
    let logits: Vec<f32> = rand_vec(rows * c, 21).iter().map(|v| v * 4.0).collect();
    let scores = [-0.5, -1.0, -2.0];
    let (temperature, top_k, top_p) = (0.7, 9, 0.8);
    // The allowed flat candidates and their scores, from the reference filter.
    let filtered: Vec<f32> = logits
        .chunks(c)
        .flat_map(|row| {
            let mut l: Vec<f32> = row.iter().map(|v| v / temperature).collect();
            reference::top_k_top_p_filter(&mut l, top_k, top_p);
            l
        })
        .collect();
    let cand = reference::beam_candidates(&filtered, &scores, c);
    let allowed = cand.iter().filter(|v| v.is_finite()).count();
    assert!(allowed >= k, "the case must leave at least k candidates");
    let pick = |seed| beam::Pick::Sample {
        temperature,
        top_k,
        top_p,
        seed,
        stream: 0,
    };
    let mut seen = std::collections::HashSet::new();
    for seed in 0..6 {
        let (sc, _, tok, par) = run_beam(rows, c, k, 1, 0, &logits, &scores, &[0; 3], pick(seed));
        let flat: Vec<usize> = tok
            .iter()
            .zip(&par)
            .map(|(&t, &p)| p as usize * c + t as usize)
            .collect();
        for (b, &i) in flat.iter().enumerate() {
            assert!(
                cand[i].is_finite(),
                "seed {seed}: drew filtered-out candidate {i}"
            );
            assert!(
                (sc[b] - cand[i]).abs() <= 1e-5 * cand[i].abs().max(1.0),
                "seed {seed}: score {} vs {}",
                sc[b],
                cand[i]
            );
            if b > 0 {
                assert!(sc[b - 1] >= sc[b], "seed {seed}: picks not sorted by score");
            }
        }
        let distinct: std::collections::HashSet<_> = flat.iter().collect();
        assert_eq!(
            distinct.len(),
            k,
            "seed {seed}: draws must be without replacement"
        );
        seen.insert(flat);
        let again = run_beam(rows, c, k, 1, 0, &logits, &scores, &[0; 3], pick(seed));
        assert_eq!(again.2, tok, "seed {seed}: same seed, same draws");
    }
    assert!(seen.len() > 1, "different seeds should draw differently");
}

#[test]
fn beam_sampling_frequencies_follow_the_probabilities() {
    // One row, 4 ids: draw 1 of them under 2000 seeds (temperature 0.5) and compare the frequencies with softmax.
    let logits = [0.0f32, 1.0, -0.5, 0.6];
    let scaled: Vec<f32> = logits.iter().map(|v| v / 0.5).collect();
    let probs: Vec<f32> = reference::log_softmax_f32(&scaled)
        .iter()
        .map(|v| v.exp())
        .collect();
    let gpu = gpu();
    let lt = gpu.upload_f32("logits", &logits, &[1, 4]).unwrap();
    let st = gpu.upload_f32("scores", &[0.0], &[1]).unwrap();
    let ht = gpu.upload_u32("hist", &[0], &[1, 1]).unwrap();
    let mut g = gpu.graph();
    let n = 2000;
    let handles: Vec<_> = (0..n)
        .map(|seed| {
            let b = beam::select(
                &mut g,
                &lt,
                &st,
                &ht,
                0,
                1,
                beam::Pick::Sample {
                    temperature: 0.5,
                    top_k: 0,
                    top_p: 1.0,
                    seed,
                    stream: 3,
                },
            )
            .unwrap();
            g.read(&b.tok)
        })
        .collect();
    let out = g.submit().unwrap();
    let mut counts = [0usize; 4];
    for h in handles {
        counts[out.u32(h)[0] as usize] += 1;
    }
    for (i, &cnt) in counts.iter().enumerate() {
        let f = cnt as f32 / n as f32;
        // 3.5 standard deviations of a binomial frequency (the seeds are fixed: no flakes).
        let tol = 3.5 * (probs[i] * (1.0 - probs[i]) / n as f32).sqrt();
        assert!(
            (f - probs[i]).abs() <= tol,
            "id {i}: frequency {f} vs probability {} (counts {counts:?})",
            probs[i]
        );
    }
}

#[test]
fn beam_select_rejects_bad_sizes() {
    let gpu = gpu();
    let lt = gpu.upload_f32("logits", &[0.0; 8], &[2, 4]).unwrap();
    let st = gpu.upload_f32("scores", &[0.0; 2], &[2]).unwrap();
    let ht = gpu.upload_u32("hist", &[0; 2], &[2, 1]).unwrap();
    let mut g = gpu.graph();
    assert!(matches!(
        beam::select(&mut g, &lt, &st, &ht, 0, 9, beam::Pick::Best),
        Err(Error::Input(_))
    ));
    assert!(matches!(
        beam::select(&mut g, &lt, &st, &ht, 1, 2, beam::Pick::Best),
        Err(Error::Shape(_))
    ));
    let bad_t = beam::Pick::Sample {
        temperature: 0.0,
        top_k: 0,
        top_p: 1.0,
        seed: 0,
        stream: 0,
    };
    assert!(matches!(
        beam::select(&mut g, &lt, &st, &ht, 0, 2, bad_t),
        Err(Error::Input(_))
    ));
}

/// Whether `gpu` should have pinned its driver's threads (a CPU adapter on Linux with two CPUs
/// or more, pinning not turned off); where not, says why the pinning test skips. Anything else
/// that left the threads unpinned ("no compute threads found") fails the tests.
fn pinning_expected(gpu: &moto::Gpu) -> bool {
    let expected = gpu.info.device_type == wgpu::DeviceType::Cpu
        && cfg!(target_os = "linux")
        && !matches!(
            gpu.pinned.skipped,
            Some("one CPU") | Some("asked for with no_pin")
        );
    if !expected {
        eprintln!("skipped: {} ({})", gpu.adapter_name(), gpu.pinned);
    }
    expected
}

#[test]
fn a_cpu_adapters_compute_threads_are_pinned_one_per_cpu() {
    // lavapipe's compute threads, left to the scheduler, ran on one CPU for most dispatches of
    // a 2-vCPU VM (gpu/lavapipe/threads.rs): a device on a CPU adapter pins them round-robin.
    // A device of its own, alive while its threads are read (tests open devices side by side:
    // a thread of another device opened in the same moment may be among them, and end early).
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    let p = &gpu.pinned;
    if !pinning_expected(&gpu) {
        return;
    }
    assert!(
        p.skipped.is_none() && !p.threads.is_empty() && p.cpus >= 2,
        "{p:?}"
    );
    let allowed = |tid: u32| -> Option<String> {
        let status = std::fs::read_to_string(format!("/proc/self/task/{tid}/status")).ok()?;
        Some(
            status
                .lines()
                .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))?
                .trim()
                .to_string(),
        )
    };
    let cpus: Vec<String> = p.threads.iter().filter_map(|&t| allowed(t)).collect();
    assert!(
        !cpus.is_empty() && cpus.iter().all(|c| c.parse::<usize>().is_ok()),
        "each thread on one CPU: {cpus:?}"
    );
    let distinct: std::collections::BTreeSet<&String> = cpus.iter().collect();
    assert!(
        distinct.len() >= cpus.len().min(2),
        "not all on one CPU: {cpus:?}"
    );
    // The thread that opened the device is not among them.
    let me = std::fs::read_link("/proc/thread-self").unwrap();
    let me: u32 = me.file_name().unwrap().to_str().unwrap().parse().unwrap();
    assert!(!p.threads.contains(&me));
}

#[test]
fn devices_opened_at_once_pin_their_own_threads() {
    // Three devices opening in three threads: each pins the workers its driver started, none
    // claims another's (while devices could open at the same moment, this failed 3 runs of 4:
    // two devices claimed the same two threads, or one claimed three).
    let opened: Vec<_> = (0..3)
        .map(|_| std::thread::spawn(|| moto::Gpu::new(&moto::GpuOptions::default()).unwrap()))
        .collect();
    let gpus: Vec<_> = opened.into_iter().map(|h| h.join().unwrap()).collect();
    if !pinning_expected(&gpus[0]) {
        return;
    }
    assert!(
        gpus.iter().all(|g| g.pinned.skipped.is_none()),
        "{:?}",
        gpus.iter().map(|g| &g.pinned).collect::<Vec<_>>()
    );
    let counts: Vec<usize> = gpus.iter().map(|g| g.pinned.threads.len()).collect();
    assert!(
        counts.iter().all(|&c| c == counts[0]),
        "threads pinned per device: {counts:?}"
    );
    let mut all: Vec<u32> = gpus.iter().flat_map(|g| g.pinned.threads.clone()).collect();
    let n = all.len();
    all.sort();
    all.dedup();
    assert_eq!(
        all.len(),
        n,
        "a thread pinned by two devices: {:?}",
        gpus.iter().map(|g| &g.pinned.threads).collect::<Vec<_>>()
    );
}

#[test]
fn a_device_opening_while_the_application_starts_threads_pins_only_its_drivers() {
    // Another thread of the application keeps starting short-lived threads of its own name
    // while a device opens: none of them is taken for one of the driver's workers (when the
    // workers were told apart by start order alone, 1 run in 8 pinned two of those threads).
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let app = {
        let stop = stop.clone();
        std::thread::Builder::new()
            .name("app-spawner".into())
            .spawn(move || {
                // Up to 64 alive at once, each for 5 ms: a new one every few µs.
                let mut alive = std::collections::VecDeque::new();
                while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                    alive.push_back(std::thread::spawn(|| {
                        std::thread::sleep(std::time::Duration::from_millis(5))
                    }));
                    if alive.len() > 64 {
                        let _ = alive.pop_front().map(|h| h.join());
                    }
                }
                alive.into_iter().for_each(|h| drop(h.join()));
            })
            .unwrap()
    };
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    let names: Vec<String> = gpu
        .pinned
        .threads
        .iter()
        .map(|t| {
            std::fs::read_to_string(format!("/proc/self/task/{t}/comm"))
                .unwrap_or_default()
                .trim()
                .to_string()
        })
        .collect();
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    app.join().unwrap();
    if !pinning_expected(&gpu) {
        return;
    }
    assert!(
        gpu.pinned.skipped.is_none() && !gpu.pinned.threads.is_empty(),
        "{:?}",
        gpu.pinned
    );
    let opener = std::fs::read_to_string("/proc/thread-self/comm")
        .unwrap()
        .trim()
        .to_string();
    assert!(
        names.iter().all(|n| *n == opener),
        "pinned threads named {names:?}, the opener {opener:?}"
    );
}

#[test]
fn subgroup_matmuls_load_x_from_a_scratch_texture_with_the_same_bits() {
    // On CPU adapters the subgroup matmuls with texture weights copy X into a scratch texture
    // first (gpu/scratch.rs), and the residual into one of its own, then apply the epilogue to
    // the accumulators (matmul::direct_epilogue_variant): a queue copy where rows are whole
    // texels 256 bytes apart, else pack_x.wgsl. Against the same matmuls loading X from its
    // buffer (mm_no_xtex; their epilogue stores Y, then reads it back with the residual), on
    // a second poisoned device: every bit equal (both sum each output in the same order,
    // whichever tile each picks), with X unaligned (K = 37), a view into a larger tensor (row
    // offset, row stride past K), a bias and a residual, GELU with and without one; f32 weights
    // at one, two, four and eight column groups, f16 weights at 8 and 16 columns per lane. Both
    // devices run each matmul in one dispatch (mm_no_tail; the rows past the last whole
    // tile apart: matmul_tail_rows_run_apart_with_the_same_bits).
    let shared = gpu();
    if shared.kernel_device() != wgpu::DeviceType::Cpu
        || !shared.caps.storage_texture
        || shared.caps.subgroup.is_none()
        || shared.overrides.mm_no_xtex
        || shared.overrides.mm_no_rtex
    {
        eprintln!(
            "skipped: {} does not run the texture-weight subgroup matmuls",
            shared.adapter_name()
        );
        return;
    }
    let one_dispatch = moto::gpu::KernelOverrides {
        mm_no_tail: true,
        ..shared.overrides
    };
    let gpu = moto::Gpu::new(&moto::GpuOptions {
        kernels: one_dispatch,
        ..Default::default()
    })
    .unwrap();
    let plain = moto::Gpu::new(&moto::GpuOptions {
        kernels: moto::gpu::KernelOverrides {
            mm_no_xtex: true,
            ..one_dispatch
        },
        ..Default::default()
    })
    .unwrap();
    gpu.set_poison(true);
    plain.set_poison(true);
    // (M, K, N, f16, row stride of X, first row, GELU, residual, variants).
    type Case = (
        usize,
        usize,
        usize,
        bool,
        usize,
        usize,
        bool,
        bool,
        &'static [Variant],
    );
    let cases: &[Case] = &[
        (
            45,
            37,
            150,
            false,
            37,
            0,
            false,
            true,
            &[Variant::Auto, Variant::Subgroup, Variant::Subgroup4],
        ),
        (
            20,
            64,
            150,
            false,
            72,
            3,
            true,
            true,
            &[Variant::Auto, Variant::Subgroup2],
        ),
        (7, 40, 64, false, 40, 0, false, true, &[Variant::Subgroup4]),
        (
            30,
            52,
            365,
            true,
            60,
            2,
            true,
            false,
            &[Variant::Auto, Variant::Subgroup2],
        ),
        // Queue copies: 64 floats are 256 bytes; rows 128 floats apart from row 3 on.
        (21, 64, 150, false, 64, 0, true, false, &[Variant::Auto]),
        (
            33,
            64,
            365,
            true,
            128,
            3,
            false,
            true,
            &[Variant::Auto, Variant::Subgroup2],
        ),
        (
            17,
            128,
            192,
            false,
            128,
            0,
            true,
            true,
            &[Variant::Auto, Variant::Subgroup4],
        ),
        // Rows of 1024 floats (4 KiB) go into textures a cache line wider (gpu/scratch.rs): X
        // and the residual queued, and X packed from rows 1030 floats apart.
        (9, 1024, 1024, false, 1024, 0, false, true, &[Variant::Auto]),
        // (Subgroup: on 16-lane subgroups Auto runs 5 rows in matmul_tex.)
        (
            5,
            1024,
            80,
            true,
            1030,
            1,
            true,
            false,
            &[Variant::Subgroup],
        ),
    ];
    for &(m, k, n, f16, ldx, first, gelu, with_res, variants) in cases {
        let x = rand_vec((first + m) * ldx, 81);
        let w = rand_vec(k * n, 82);
        let b = rand_vec(n, 83);
        let r = rand_vec(m * n, 84);
        let act = if gelu { Act::Gelu } else { Act::None };
        let run = |dev: &std::sync::Arc<moto::Gpu>, v: Variant| {
            let pw =
                PackedWeight::new_in(dev, "w", &w, k, n, WeightLayout::OutIn, Some(&b), f16, true)
                    .unwrap();
            let xt = dev.upload_f32("x", &x, &[first + m, ldx]).unwrap();
            let rt = dev.upload_f32("r", &r, &[m, n]).unwrap();
            let y = dev.alloc(&[m, n], DType::F32).unwrap();
            let mut g = dev.graph();
            let epi = Epilogue {
                act: gelu.then_some(Act::Gelu),
                residual: with_res.then_some(&rt),
            };
            let args = MatmulArgs {
                x: &xt.offset_view(first * ldx, &[m, ldx]),
                w: &pw,
                y: &y,
                m,
                batch: 1,
                ldx,
                ldy: n,
                sx: 0,
                sb: 0,
                sy: 0,
                ldr: n,
                sr: 0,
                epi,
                variant: v,
            };
            matmul::record(&mut g, &args).unwrap();
            let copies = g.copy_count();
            let h = g.read(&y);
            let (out, times) = g.submit_profiled().unwrap();
            (
                out.f32(h),
                times.iter().map(|t| t.label).collect::<Vec<_>>(),
                copies,
            )
        };
        let xr: Vec<f32> = (0..m)
            .flat_map(|i| x[(first + i) * ldx..][..k].to_vec())
            .collect();
        let wr: Vec<f32> = if f16 {
            w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect()
        } else {
            w.clone()
        };
        let want = reference::matmul(
            &xr,
            &wr,
            Some(&b),
            with_res.then_some(&r[..]),
            m,
            k,
            n,
            WeightLayout::OutIn,
            act,
        );
        // X, then the residual: queued where their rows are whole texels 256 bytes apart.
        let (x_queued, r_queued) = (k % 4 == 0 && ldx % 64 == 0, n % 64 == 0);
        let packs = !x_queued as usize + (with_res && !r_queued) as usize;
        let queued = x_queued as usize + (with_res && r_queued) as usize;
        for &v in variants {
            let (tex, kernels, copies) = run(&gpu, v);
            let (buf, kernels_buf, copies_buf) = run(&plain, v);
            let what = format!("{m}x{k}x{n} f16={f16} ldx {ldx} from row {first} GELU {gelu} residual {with_res} {v:?}");
            assert!(
                kernels_buf.len() == 1
                    && kernels_buf[0].starts_with("matmul_sg")
                    && copies_buf == 0,
                "{what}: {kernels_buf:?}"
            );
            // Auto and Subgroup pick their tile and column groups by where X comes from
            // (matmul::texture_rows_cap), so the two may run different kernels; a forced
            // column-group count runs the same.
            assert_eq!(
                (kernels.len(), copies),
                (packs + 1, queued),
                "{what}: {kernels:?}"
            );
            assert!(
                kernels[..packs].iter().all(|k| *k == "pack_x"),
                "{what}: {kernels:?}"
            );
            let mm = kernels[packs];
            assert!(
                mm.starts_with("matmul_sg")
                    && (matches!(v, Variant::Auto | Variant::Subgroup) || mm == kernels_buf[0]),
                "{what}: {kernels:?} against {kernels_buf:?}"
            );
            assert_close(&what, &tex, &want, 1e-5);
            assert!(
                tex.iter()
                    .zip(&buf)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{what}: X and the residual from textures changed bits"
            );
        }
    }
}

#[test]
fn matmul_tail_rows_run_apart_with_the_same_bits() {
    // On CPU adapters a texture-weight matmul whose last row tile would be at most half full
    // runs those rows apart (matmul::tail_rows): 1–2 rows in matmul_tex, 3–8 in one 8-row
    // tile of the subgroup kernel (matmul::SUBGROUP_MIN_ROWS). Against one dispatch
    // (mm_no_tail) on a second poisoned device: every bit equal (both kernels sum each
    // output in the same order), with a bias, GELU and a residual, X a view from row 2 with a
    // row stride past K, f32 and f16 weights; and against the f64 reference.
    let shared = gpu();
    if shared.kernel_device() != wgpu::DeviceType::Cpu
        || !shared.caps.storage_texture
        || shared.caps.subgroup != Some(8)
        || !default_choices(&shared)
    {
        eprintln!("skipped: {} does not split matmul row tiles as listed (8-lane subgroups, texture weights, default kernel choices)", shared.adapter_name());
        return;
    }
    let whole = moto::Gpu::new(&moto::GpuOptions {
        kernels: moto::gpu::KernelOverrides {
            mm_no_tail: true,
            ..shared.overrides
        },
        ..Default::default()
    })
    .unwrap();
    whole.set_poison(true);
    // (M, K, N, f16, variant, kernels with the tail apart); two column groups take 16-row tiles
    // where X is a texture.
    type Case = (usize, usize, usize, bool, Variant, &'static [&'static str]);
    let cases: &[Case] = &[
        (
            18,
            64,
            150,
            false,
            Variant::Subgroup2,
            &["matmul_sg2", "matmul_tex"],
        ),
        (
            20,
            64,
            150,
            false,
            Variant::Subgroup2,
            &["matmul_sg2", "matmul_sg2"],
        ),
        (
            24,
            64,
            150,
            false,
            Variant::Subgroup2,
            &["matmul_sg2", "matmul_sg2"],
        ),
        // Four column groups: 8-row tiles, 3 rows past 32 (the tail at two column groups).
        (
            35,
            44,
            64,
            false,
            Variant::Subgroup4,
            &["matmul_sg4", "matmul_sg2"],
        ),
        (
            33,
            44,
            64,
            false,
            Variant::Subgroup4,
            &["matmul_sg4", "matmul_tex"],
        ),
        (
            21,
            52,
            365,
            true,
            Variant::Subgroup2,
            &["matmul_sg_h8", "matmul_sg_h8"],
        ),
        (
            19,
            52,
            365,
            true,
            Variant::Subgroup2,
            &["matmul_sg_h8", "matmul_sg_h8"],
        ),
        (
            17,
            52,
            365,
            true,
            Variant::Subgroup2,
            &["matmul_sg_h8", "matmul_tex"],
        ),
        // 13 rows past 16, 5 past 8: padded, one dispatch.
        (29, 64, 150, false, Variant::Subgroup2, &["matmul_sg2"]),
        (37, 44, 64, false, Variant::Subgroup4, &["matmul_sg4"]),
    ];
    for &(m, k, n, f16, v, kernels) in cases {
        let ldx = k + 3;
        let x = rand_vec((2 + m) * ldx, 61);
        let w = rand_vec(k * n, 62);
        let b = rand_vec(n, 63);
        let r = rand_vec(m * n, 64);
        let run = |dev: &std::sync::Arc<moto::Gpu>| {
            let pw =
                PackedWeight::new_in(dev, "w", &w, k, n, WeightLayout::OutIn, Some(&b), f16, true)
                    .unwrap();
            let xt = dev.upload_f32("x", &x, &[2 + m, ldx]).unwrap();
            let rt = dev.upload_f32("r", &r, &[m, n]).unwrap();
            let y = dev.alloc(&[m, n], DType::F32).unwrap();
            let mut g = dev.graph();
            let epi = Epilogue {
                act: Some(Act::Gelu),
                residual: Some(&rt),
            };
            let args = MatmulArgs {
                x: &xt.offset_view(2 * ldx, &[m, ldx]),
                w: &pw,
                y: &y,
                m,
                batch: 1,
                ldx,
                ldy: n,
                sx: 0,
                sb: 0,
                sy: 0,
                ldr: n,
                sr: 0,
                epi,
                variant: v,
            };
            matmul::record(&mut g, &args).unwrap();
            let h = g.read(&y);
            let (out, times) = g.submit_profiled().unwrap();
            (
                out.f32(h),
                times
                    .iter()
                    .map(|t| t.label)
                    .filter(|&l| l != "pack_x")
                    .collect::<Vec<_>>(),
            )
        };
        let what = format!("{m}x{k}x{n} f16={f16} {v:?}");
        let ((split, labels), (one, one_labels)) = (run(&shared), run(&whole));
        assert_eq!(labels, kernels, "{what}");
        assert_eq!(one_labels, kernels[..1], "{what}: mm_no_tail");
        let xr: Vec<f32> = (0..m)
            .flat_map(|i| x[(2 + i) * ldx..][..k].to_vec())
            .collect();
        let wr: Vec<f32> = if f16 {
            w.iter().map(|&v| half::f16::from_f32(v).to_f32()).collect()
        } else {
            w.clone()
        };
        assert_close(
            &what,
            &split,
            &reference::matmul(
                &xr,
                &wr,
                Some(&b),
                Some(&r),
                m,
                k,
                n,
                WeightLayout::OutIn,
                Act::Gelu,
            ),
            1e-5,
        );
        assert!(
            split
                .iter()
                .zip(&one)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{what}: the tail apart changed bits"
        );
    }
}
