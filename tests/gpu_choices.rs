//! The kernel choices a real GPU makes, run on the test adapter against the official fixtures.
//! CI has only lavapipe, which picks CPU kernels (weight textures, one-subgroup workgroups,
//! 40–64-row tiles, beams decoded together); a device opened with `KernelOverrides::kernels_for` = GPU picks
//! what a discrete GPU would (buffer weights, 64-invocation workgroups, 32-row tiles, one
//! workgroup per beam), so those paths are checked for correctness here, at this adapter's
//! subgroup size.

mod common;
use common::*;
use moto::checkpoint::convert::StoreDType;
use moto::gpu::KernelOverrides;
use moto::models::moto_gpt::MotoGpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::ops::matmul::{self, Epilogue, PackedWeight, WeightLayout};
use moto::pipelines::generate::{self, Decoding};
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::{Gpu, GpuOptions};

/// The kernels run by matmuls of 197 rows (f32 and f16 weights) and of 1 row, on a device
/// of its own (profiling collects every submission of its device).
fn matmul_kernels(ov: KernelOverrides) -> Vec<&'static str> {
    let g = Gpu::new(&GpuOptions {
        kernels: ov,
        ..Default::default()
    })
    .unwrap();
    let (k, n) = (64, 192);
    let w = rand_vec(k * n, 2);
    let run = || {
        let mut graph = g.graph();
        for (m, f16) in [
            (197, false),
            (197, true),
            (1, false),
            (2, false),
            (3, false),
            (5, true),
        ] {
            let x = g.upload_f32("x", &rand_vec(m * k, 1), &[m, k])?;
            let pw = PackedWeight::new_as(&g, "w", &w, k, n, WeightLayout::OutIn, None, f16)?;
            let y = matmul::matmul(&mut graph, &x, &pw, Epilogue::default())?;
            graph.read(&y);
        }
        graph.submit().map(|_| ())
    };
    let ((), times) = g.profiled(run).unwrap();
    times.iter().map(|t| t.label).collect()
}

#[test]
fn gpu_choices_run_other_kernels_than_cpu_choices() {
    let g = gpu_choices();
    if !g.caps.timestamp {
        eprintln!("adapter without timestamp queries: kernel names cannot be profiled");
        return;
    }
    // A GPU keeps weights in buffers and runs the tiled kernel, split-K at 1–16 rows.
    assert_eq!(
        matmul_kernels(for_kind(wgpu::DeviceType::DiscreteGpu)),
        [
            "matmul_tiled",
            "matmul_tiled",
            "matmul_splitk",
            "matmul_splitk",
            "matmul_splitk",
            "matmul_splitk"
        ]
    );
    let tiled_only = KernelOverrides {
        mm_no_splitk: true,
        ..for_kind(wgpu::DeviceType::DiscreteGpu)
    };
    assert_eq!(
        matmul_kernels(tiled_only),
        ["matmul_tiled"; 6],
        "--force mm-no-splitk"
    );
    let pw = PackedWeight::new(
        &g,
        "w",
        &rand_vec(6 * 10, 1),
        6,
        10,
        WeightLayout::OutIn,
        None,
    )
    .unwrap();
    assert!(
        pw.buffer().is_some(),
        "GPU choices keep f32 weights in buffers"
    );
    if g.caps.storage_texture && g.caps.f16 && g.caps.subgroup.is_some() {
        // (Above 8 rows X goes to a scratch texture first: at K = 64, rows of 256 bytes, by a
        // queue copy, which is no dispatch. 197 rows are 12 tiles of 16 and 5 rows apart, in
        // one 8-row tile of the same kernel; 1 and 2 rows run matmul_tex, 3 to 8 rows one 8-row
        // tile of the subgroup kernel: matmul::SUBGROUP_MIN_ROWS. On subgroups of 16 lanes,
        // llvmpipe's at 512-bit vectors, a row tile is 16 rows, mostly padding for a few: the
        // 5-row tail of 197 and 3 or 5 rows run matmul_tex; N = 192 (48 vec4 columns) takes one
        // column group per lane, three subgroups, where two groups would pad it to 64.)
        // The row tiles follow the lane count: the exact kernels are listed for llvmpipe's
        // subgroups at 256- and 512-bit vectors; at other sizes CPU choices only run no GPU kernel.
        let got = matmul_kernels(for_kind(wgpu::DeviceType::Cpu));
        match g.caps.subgroup {
            Some(8) => assert_eq!(
                got,
                [
                    "matmul_sg2",
                    "matmul_sg2",
                    "matmul_sg_h8",
                    "matmul_sg_h8",
                    "matmul_tex",
                    "matmul_tex",
                    "matmul_sg2",
                    "matmul_sg_h8"
                ],
                "CPU choices"
            ),
            Some(16) => assert_eq!(
                got,
                [
                    "matmul_sg",
                    "matmul_tex",
                    "matmul_sg_h8",
                    "matmul_tex",
                    "matmul_tex",
                    "matmul_tex",
                    "matmul_tex",
                    "matmul_tex"
                ],
                "CPU choices"
            ),
            _ => assert!(
                got.len() >= 6
                    && got
                        .iter()
                        .all(|k| !k.starts_with("matmul_tiled") && !k.starts_with("matmul_splitk")),
                "CPU choices: {got:?}"
            ),
        }
        // --force mm-no-tiled: the kernels GPUs ran before the tiled one (one column group per
        // lane, f16 weights 4 per load, 1 row in the portable kernel).
        let old = KernelOverrides {
            mm_no_tiled: true,
            ..for_kind(wgpu::DeviceType::DiscreteGpu)
        };
        assert_eq!(
            matmul_kernels(old),
            [
                "matmul_sg",
                "matmul_sg",
                "matmul",
                "matmul",
                "matmul",
                "matmul"
            ],
            "GPU choices without the tiled kernel"
        );
    }
}

#[test]
fn the_tiled_row_tile_override_holds_at_every_row_count() {
    // 20 rows take 32-row tiles and 197 rows 64-row ones; --force mm-tiled-rows=1 gives both one
    // pipeline of 16-row tiles, with outputs that match the reference.
    let (k, n) = (64, 136);
    let w = rand_vec(k * n, 5);
    let pipelines = |tr: Option<u32>| {
        let g = Gpu::new(&GpuOptions {
            kernels: KernelOverrides {
                mm_tiled_rows: tr,
                ..for_kind(wgpu::DeviceType::DiscreteGpu)
            },
            ..Default::default()
        })
        .unwrap();
        g.set_poison(true);
        let pw = PackedWeight::new(&g, "w", &w, k, n, WeightLayout::OutIn, None).unwrap();
        for m in [20, 197] {
            let x = rand_vec(m * k, m as u64);
            let mut graph = g.graph();
            let y = matmul::matmul(
                &mut graph,
                &g.upload_f32("x", &x, &[m, k]).unwrap(),
                &pw,
                Epilogue::default(),
            )
            .unwrap();
            let h = graph.read(&y);
            let got = graph.submit().unwrap().f32(h);
            let want = moto::ops::reference::matmul(
                &x,
                &w,
                None,
                None,
                m,
                k,
                n,
                WeightLayout::OutIn,
                matmul::Act::None,
            );
            assert_close(&format!("tiled rows {tr:?}, {m} rows"), &got, &want, 1e-5);
        }
        g.pipeline_count()
    };
    assert_eq!(
        pipelines(None),
        pipelines(Some(1)) + 1,
        "one tiled pipeline fewer with the override"
    );
}

#[test]
fn tokenizer_matches_with_gpu_choices() {
    let g = gpu_choices();
    let m = LatentMotionTokenizer::load(&g, &converted("latent_motion_tokenizer")).unwrap();
    check_tokenizer_fixture(&m, 1e-4, "GPU choices");
}

/// Greedy and beam-3 decoding with the KV cache: one new query per sequence (the decoding
/// attention, one workgroup per beam on GPUs) over a prefix stored once.
fn check_decoding(m: &MotoGpt, fr: &[f32], tol: f64, what: &str) {
    let ex = "expected/moto_gpt_pretrained.safetensors";
    let p = m.prepare(fr, INSTR, false).unwrap();
    check_greedy_fixture(m, &p, true, tol, what);
    let mut ids = vec![0u32; 16];
    for s in 0..2 {
        let st = generate::decode_step(m, &p, &ids, s, &Decoding::Beam(3), true).unwrap();
        assert_eq!(
            st.ids,
            ids_of(
                ex,
                &format!("beam3.buffer_len{}.latent_motion_id_preds", s + 1)
            ),
            "{what}: beam step {s}"
        );
        ids[s * 8..(s + 1) * 8].copy_from_slice(&st.ids);
    }
}

#[test]
fn gpt_decoding_matches_with_gpu_choices() {
    let g = gpu_choices();
    let m = MotoGpt::load(&g, &converted("moto_gpt_pretrained")).unwrap();
    let fr = clip_frames(&m.cfg.preprocess, &["f000"]);
    check_decoding(&m, &fr[0], 1e-4, "GPU choices");
}

#[test]
fn f16_gpt_decoding_matches_with_gpu_choices() {
    let g = gpu_choices();
    let m = MotoGpt::load(&g, &converted_as("moto_gpt_pretrained", StoreDType::F16)).unwrap();
    let fr = clip_frames(&m.cfg.preprocess, &["f000"]);
    check_decoding(&m, &fr[0], 1e-2, "GPU choices, f16 weights");
}

#[test]
fn policy_matches_with_gpu_choices() {
    let g = gpu_choices();
    let model = "moto_gpt_finetuned_calvin";
    let ex = format!("expected/{model}.safetensors");
    for (mlmp, key) in [(1u8, "mlmp1"), (0, "mlmp0")] {
        let m = MotoGpt::load(&g, &converted(model)).unwrap();
        let fr = clip_frames(&m.cfg.preprocess, &["f000"]);
        let mut pol = Policy::new(
            m,
            PolicyOptions {
                chunk: Some(8),
                mlmp,
                binary_gripper: true,
                ..Default::default()
            },
        )
        .unwrap();
        let st = pol.step(&fr[0], INSTR).unwrap();
        assert_close(
            &format!("GPU choices: {key} actions"),
            &st.actions.concat(),
            &fixture_f32(&ex, &format!("{key}.step_action")).0,
            1e-4,
        );
        if mlmp == 0 {
            for s in 0..2 {
                assert_eq!(
                    st.latent_ids[s],
                    ids_of(
                        &ex,
                        &format!("mlmp0.buffer_len{}.latent_motion_id_preds", s + 1)
                    ),
                    "GPU choices: MLMP 0 ids step {s}"
                );
            }
        }
    }
}

/// Norms of narrow rows (at most one vec4 chunk per lane) in a GPU's 64-invocation
/// workgroups write every row: with the `num_subgroups` builtin in the kernel, llvmpipe at 4-
/// and 8-lane subgroups left the rows of subgroups 4–7 unwritten.
#[test]
fn narrow_norms_in_several_subgroups_write_every_row() {
    let g = gpu_choices();
    for &(rows, d) in &[(8, 4), (9, 8), (16, 16), (65, 32), (130, 20), (16, 64)] {
        let x = rand_vec(rows * d, d as u64);
        let (gm, bt) = (rand_vec(d, 1), rand_vec(d, 2));
        let (xt, gt, btt) = (
            g.upload_f32("x", &x, &[rows, d]).unwrap(),
            g.upload_f32("g", &gm, &[d]).unwrap(),
            g.upload_f32("b", &bt, &[d]).unwrap(),
        );
        let mut graph = g.graph();
        let ln = moto::ops::norm::layer_norm(&mut graph, &xt, &gt, &btt, 1e-5).unwrap();
        let rms = moto::ops::norm::rms_norm(&mut graph, &xt, &gt, 1e-6).unwrap();
        let (h1, h2) = (graph.read(&ln), graph.read(&rms));
        let out = graph.submit().unwrap();
        assert_close(
            &format!("GPU choices: layernorm {rows}x{d}"),
            &out.f32(h1),
            &moto::ops::reference::norm(&x, &gm, Some(&bt), d, 1e-5),
            1e-5,
        );
        assert_close(
            &format!("GPU choices: rmsnorm {rows}x{d}"),
            &out.f32(h2),
            &moto::ops::reference::norm(&x, &gm, None, d, 1e-6),
            1e-5,
        );
    }
}
