//! The cooperative-matrix (tensor-core) matmul, matmul_coop.wgsl, on a device opened as
//! `moto bench --force mm-coop` opens one (`KernelOverrides::mm_coop`). It needs 16×16×16 f16 → f32 cooperative matrices, which
//! lavapipe does not have: there the same kernel runs with those operations emulated
//! (`Variant::CoopEmulated`: tile loads, f16 staging, fragment offsets and the epilogue as
//! written), tests/shaders.rs checks its SPIR-V, and `scripts/gpu-check` runs the rest on a GPU.

mod common;
use common::*;
use moto::gpu::KernelOverrides;
use moto::models::moto_gpt::MotoGpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::ops::matmul::{self, Act, Epilogue, PackedWeight, Variant, WeightLayout};
use moto::ops::reference;
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::{Error, Gpu, GpuOptions};
use std::sync::{Arc, OnceLock};

/// The device with cooperative matrices and GPU kernel choices, or `None` where the adapter
/// has no 16×16×16 f16 ones.
fn coop_gpu() -> Option<Arc<Gpu>> {
    static G: OnceLock<Option<Arc<Gpu>>> = OnceLock::new();
    G.get_or_init(|| {
        let ov = KernelOverrides { mm_coop: true, kernels_for: Some(wgpu::DeviceType::DiscreteGpu), ..Default::default() };
        let g = Gpu::new(&GpuOptions { kernels: ov, ..Default::default() }).expect("tests need a GPU adapter");
        if !g.caps.coop {
            eprintln!("{}: no 16x16x16 f16 cooperative matrices, the cooperative-matrix matmul is not run", g.adapter_name());
            return None;
        }
        g.set_poison(true);
        Some(g)
    })
    .clone()
}

fn round_f16(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
}

#[test]
fn coop_matmul_is_refused_without_cooperative_matrices() {
    let g = gpu();
    if g.caps.coop {
        return; // opened with mm_coop on an adapter that has them
    }
    let xt = g.upload_f32("x", &rand_vec(20 * 8, 1), &[20, 8]).unwrap();
    let pw = PackedWeight::new_in(
        &g,
        "w",
        &rand_vec(8 * 16, 2),
        8,
        16,
        WeightLayout::InOut,
        None,
        false,
        false,
    )
    .unwrap();
    let err = matmul::matmul_variant(&mut g.graph(), &xt, &pw, Epilogue::default(), Variant::Coop)
        .unwrap_err();
    assert!(
        matches!(err, Error::Gpu(_)) && err.to_string().contains("mm-coop"),
        "{err}"
    );
}

/// With X and W rounded to f16 on the host, the f64 reference sees what the tensor cores see:
/// what is left is f32 accumulation, so any misplaced fragment, stage or edge shows. Sizes off
/// the 64 × 64 × 32 tiles, every epilogue, f32 and f16 weights, both layouts.
fn check_against_reference(g: &Arc<Gpu>, v: Variant) {
    let shapes = [
        (17, 16, 16),
        (197, 100, 150),
        (64, 64, 64),
        (130, 300, 77),
        (150, 40, 202),
        (33, 3, 5),
    ];
    let acts = [Act::None, Act::Gelu, Act::Relu, Act::Tanh, Act::GeluTanh];
    for (i, &(m, k, n)) in shapes.iter().enumerate() {
        for f16 in [false, true] {
            let seed = 10 * i as u64 + f16 as u64;
            let (x, w, b, r) = (
                rand_vec(m * k, seed),
                rand_vec(k * n, seed + 1),
                rand_vec(n, seed + 2),
                rand_vec(m * n, seed + 3),
            );
            let layout = if i % 2 == 0 {
                WeightLayout::OutIn
            } else {
                WeightLayout::InOut
            };
            let act = acts[i % acts.len()];
            let (with_bias, with_res) = (i % 2 == 1, i % 3 != 2);
            let xt = g.upload_f32("x", &x, &[m, k]).unwrap();
            let rt = g.upload_f32("r", &r, &[m, n]).unwrap();
            let pw = PackedWeight::new_in(
                g,
                "w",
                &w,
                k,
                n,
                layout,
                with_bias.then_some(&b[..]),
                f16,
                false,
            )
            .unwrap();
            let mut graph = g.graph();
            let y = matmul::matmul_variant(
                &mut graph,
                &xt,
                &pw,
                Epilogue {
                    act: Some(act),
                    residual: with_res.then_some(&rt),
                },
                v,
            )
            .unwrap();
            let h = graph.read(&y);
            let got = graph.submit().unwrap().f32(h);
            let what = format!("{v:?} matmul {m}x{k}x{n} {layout:?} {act:?} bias={with_bias} res={with_res} f16 weights={f16}");
            let want = reference::matmul(
                &round_f16(&x),
                &round_f16(&w),
                with_bias.then_some(&b[..]),
                with_res.then_some(&r[..]),
                m,
                k,
                n,
                layout,
                act,
            );
            assert_close(&what, &got, &want, 1e-4);
            // Against the unrounded inputs: the precision the f16 rounding of X costs.
            let exact = reference::matmul(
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
            assert_close(&format!("{what} (unrounded)"), &got, &exact, 1e-2);
        }
    }
}

fn check_batched(g: &Arc<Gpu>, v: Variant) {
    let (batch, m, k, n) = (3, 70, 24, 13);
    let x = round_f16(&rand_vec(batch * m * k, 7));
    let ws: Vec<Vec<f32>> = (0..batch)
        .map(|i| round_f16(&rand_vec(k * n, 70 + i as u64)))
        .collect();
    let (got, want) = batched_matmul(g, v, &x, &ws, m, k, n);
    assert_close(&format!("{v:?} batched matmul"), &got, &want, 1e-4);
}

/// The kernel with its cooperative-matrix operations emulated, on the test adapter.
#[test]
fn coop_kernel_with_emulated_fragments_matches_the_reference() {
    let g = gpu();
    // The emulation holds a 16 × 16 fragment in 8 to 64 lanes (lavapipe at 128 bits has 4).
    if !g.caps.f16
        || g.caps
            .subgroup
            .is_none_or(|s| ![8, 16, 32, 64].contains(&s))
    {
        let err = matmul::matmul_variant(
            &mut g.graph(),
            &g.upload_f32("x", &[0.0; 8], &[1, 8]).unwrap(),
            &PackedWeight::new_in(
                &g,
                "w",
                &[0.0; 32],
                8,
                4,
                WeightLayout::InOut,
                None,
                false,
                false,
            )
            .unwrap(),
            Epilogue::default(),
            Variant::CoopEmulated,
        )
        .unwrap_err();
        assert!(err.to_string().contains("subgroup"), "{err}");
        return;
    }
    check_against_reference(&g, Variant::CoopEmulated);
    check_batched(&g, Variant::CoopEmulated);
}

#[test]
fn coop_matmul_matches_the_reference_on_f16_rounded_inputs() {
    let Some(g) = coop_gpu() else { return };
    check_against_reference(&g, Variant::Coop);
    check_batched(&g, Variant::Coop);
    // Auto picks it above 16 rows and keeps split-K below.
    let xt = g.upload_f32("x", &rand_vec(40 * 8, 5), &[40, 8]).unwrap();
    let x1 = g.upload_f32("x1", &rand_vec(8, 6), &[1, 8]).unwrap();
    let pw = PackedWeight::new(
        &g,
        "w",
        &rand_vec(8 * 16, 7),
        8,
        16,
        WeightLayout::OutIn,
        None,
    )
    .unwrap();
    let ((), times) = g
        .profiled(|| {
            let mut graph = g.graph();
            for x in [&xt, &x1] {
                let y = matmul::matmul(&mut graph, x, &pw, Epilogue::default())?;
                graph.read(&y);
            }
            graph.submit().map(|_| ())
        })
        .unwrap();
    if g.caps.timestamp {
        assert_eq!(
            times.iter().map(|t| t.label).collect::<Vec<_>>(),
            ["matmul_coop", "matmul_splitk"]
        );
    }
}

/// The models with X rounded to f16 in every matmul of more than 16 rows: within 1e-2 of the
/// fixtures, as f16 weights must be, with the same ids.
#[test]
fn coop_models_match_the_fixtures() {
    let Some(g) = coop_gpu() else { return };
    let m = LatentMotionTokenizer::load(&g, &converted("latent_motion_tokenizer")).unwrap();
    check_tokenizer_fixture(&m, 1e-2, "coop");
    let gpt = MotoGpt::load(&g, &converted("moto_gpt_pretrained")).unwrap();
    let p = gpt
        .prepare(
            &clip_frames(&gpt.cfg.preprocess, &["f000"])[0],
            INSTR,
            false,
        )
        .unwrap();
    check_greedy_fixture(&gpt, &p, true, 1e-2, "coop");

    let model = "moto_gpt_finetuned_calvin";
    let ex = format!("expected/{model}.safetensors");
    let m = MotoGpt::load(&g, &converted(model)).unwrap();
    let fr = clip_frames(&m.cfg.preprocess, &["f000"]);
    let mut pol = Policy::new(
        m,
        PolicyOptions {
            chunk: Some(8),
            mlmp: 1,
            binary_gripper: true,
            ..Default::default()
        },
    )
    .unwrap();
    let st = pol.step(&fr[0], INSTR).unwrap();
    assert_close(
        "coop: MLMP 1 actions",
        &st.actions.concat(),
        &fixture_f32(&ex, "mlmp1.step_action").0,
        1e-2,
    );
}
