//! Models at other sizes than the official fixtures (tests/fixtures/variant, made by
//! scripts/variant-fixtures.py): 48 px frames in 8 px patches, head dims 11, 12, 8 and 10, widths
//! that are not multiples of 4, 5 motion queries, 100 codes of 20, 3 steps, chunk 4, 5-dim
//! actions, a T5 whose heads × d_kv (30) differs from d_model (52), on other inputs: frames of three
//! sample clips (320 × 256 and 200 × 200) and an RT-1 instruction. Every size is read from the
//! configs; these tests fail where one is taken from elsewhere. `MOTO_VARIANT=DIR` runs them on
//! another such set (`scripts/variant-fixtures.py --sizes released --out DIR`: the released sizes).

mod common;
use common::*;
use moto::checkpoint::convert::StoreDType;
use moto::models::moto_gpt::MotoGpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::pipelines::generate;
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::Gpu;
use std::path::PathBuf;
use std::sync::Arc;

/// The fixture set: `MOTO_VARIANT`, else tests/fixtures/variant.
fn set() -> PathBuf {
    std::env::var_os("MOTO_VARIANT")
        .map(PathBuf::from)
        .unwrap_or_else(|| fixtures().join("variant"))
}

/// The expected outputs (an absolute path: `fixtures().join` keeps it).
fn ex() -> String {
    set()
        .join("expected/variant.safetensors")
        .to_string_lossy()
        .into_owned()
}

fn committed_set() -> bool {
    std::env::var_os("MOTO_VARIANT").is_none()
}
const INSTRUCTION: &str = "move pepsi can near coke can";
/// Frames of three sample clips (RT-1 320 × 256, CALVIN 200 × 200): pairs across clips make
/// the random tokenizer's ids differ from pair to pair.
const FRAMES: [&str; 5] = [
    "fractal20220817_eps_00084175/000",
    "fractal20220817_eps_00084175/030",
    "fractal20220817_eps_00083076/015",
    "task_ABC_D_validation_eps_13126_13190/000",
    "task_ABC_D_validation_eps_13126_13190/060",
];

/// Sample frames (weights/samples), preprocessed for a model.
fn frames(pre: &moto::config::Preprocess, names: &[&str]) -> Vec<Vec<f32>> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/samples");
    names
        .iter()
        .map(|f| {
            moto::image::RgbImage::load(&dir.join(format!("{f}.png")))
                .unwrap()
                .preprocess(pre)
                .unwrap()
        })
        .collect()
}

/// A variant model, converted once per test binary.
fn variant(model: &str, dtype: StoreDType) -> PathBuf {
    converted_from(&set().join("official"), model, dtype)
}

#[test]
fn tokenizer_at_other_sizes_matches_the_reference() {
    check_tokenizer(&gpu(), StoreDType::F32, 1e-4);
}

#[test]
fn tokenizer_at_other_sizes_matches_with_gpu_choices() {
    check_tokenizer(&gpu_choices(), StoreDType::F32, 1e-4);
}

#[test]
fn moto_gpt_at_other_sizes_matches_the_reference() {
    check_moto_gpt(&gpu(), StoreDType::F32, 1e-4);
}

/// f16 weights at these sizes (widths that are no multiple of 16 keep buffer weights).
#[test]
fn f16_variants_match_within_1e2_with_identical_ids() {
    check_tokenizer(&gpu(), StoreDType::F16, 1e-2);
    check_moto_gpt(&gpu(), StoreDType::F16, 1e-2);
}

#[test]
fn moto_gpt_at_other_sizes_matches_with_gpu_choices() {
    check_moto_gpt(&gpu_choices(), StoreDType::F32, 1e-4);
}

/// The tokenizer within `tol` of the reference, ids exact.
fn check_tokenizer(gpu: &Arc<Gpu>, dtype: StoreDType, tol: f64) {
    let m = LatentMotionTokenizer::load(gpu, &variant("latent_motion_tokenizer", dtype)).unwrap();
    if committed_set() {
        assert_eq!(
            (
                m.cfg.preprocess.size,
                m.cfg.m_former.query_num,
                m.cfg.codebook_size
            ),
            (48, 5, 100)
        );
    }
    let fr = frames(&m.cfg.preprocess, &FRAMES);
    let enc = m.encode(&fr, true).unwrap();
    let d = enc.dump.unwrap();
    assert_close("MAE", &d.mae, &fixture_f32(&ex(), "tokenizer.mae").0, tol);
    assert_close(
        "M-Former queries",
        &d.queries,
        &fixture_f32(&ex(), "tokenizer.queries").0,
        tol,
    );
    assert_close(
        "vq_down",
        &d.vq_down,
        &fixture_f32(&ex(), "tokenizer.vq_down").0,
        tol,
    );
    let ids: Vec<i64> = enc.ids.iter().flatten().map(|&v| v as i64).collect();
    assert_eq!(
        ids,
        fixture_int(&ex(), "tokenizer.ids").0,
        "motion token ids"
    );
    let recons: Vec<f32> = m.decode(&fr[..4], &enc.ids).unwrap().concat();
    assert_close(
        "decode",
        &recons,
        &fixture_f32(&ex(), "tokenizer.recons").0,
        tol,
    );
}

/// T5, GPT passes, decoding, scoring and policy steps within `tol` of the reference, ids exact.
fn check_moto_gpt(gpu: &Arc<Gpu>, dtype: StoreDType, tol: f64) {
    let m = MotoGpt::load(gpu, &variant("moto_gpt_finetuned", dtype)).unwrap();
    let (t, nl, act_dim) = (
        m.cfg.sequence_length,
        m.cfg.per_latent_motion_len,
        m.cfg.act_dim,
    );
    if committed_set() {
        assert_eq!((t, m.cfg.chunk_size, nl, act_dim), (3, 4, 5, 5));
    }
    let fr = frames(&m.cfg.preprocess, &FRAMES[..1]).remove(0);
    let b = m.text.encode_batch(&[INSTRUCTION]).unwrap();
    assert_eq!(b.ids, ids_of(&ex(), "gpt.language"));
    let mut g = m.gpu.graph();
    let y = m
        .model_lang
        .forward(&mut g, &b.ids, &b.mask, 1, b.len)
        .unwrap();
    let h = g.read(&y);
    assert_close(
        "T5",
        &g.submit().unwrap().f32(h),
        &fixture_f32(&ex(), "gpt.t5").0,
        tol,
    );

    let ids = ids_of(&ex(), "gpt.ids");
    for (keep, key) in [(false, "mlmp1"), (true, "mlmp0")] {
        let p = m.prepare(&fr, INSTRUCTION, keep).unwrap();
        let out = generate::full_forward(&m, &p, &ids, true).unwrap();
        assert_eq!(
            out.mask,
            ids_of(&ex(), &format!("gpt.{key}.mask")),
            "{key} mask"
        );
        assert_close(
            &format!("{key} stacked inputs"),
            &out.stacked,
            &fixture_f32(&ex(), &format!("gpt.{key}.stacked")).0,
            tol,
        );
        assert_close(
            &format!("{key} hidden"),
            &out.hidden,
            &fixture_f32(&ex(), &format!("gpt.{key}.hidden")).0,
            tol,
        );
        assert_close(
            &format!("{key} latent logits"),
            &out.latent_logits,
            &fixture_f32(&ex(), &format!("gpt.{key}.logits")).0,
            tol,
        );
        assert_close(
            &format!("{key} arm"),
            &out.arm,
            &fixture_f32(&ex(), &format!("gpt.{key}.arm")).0,
            tol,
        );
        assert_close(
            &format!("{key} gripper"),
            &out.gripper,
            &fixture_f32(&ex(), &format!("gpt.{key}.gripper")).0,
            tol,
        );
    }

    // Greedy decoding of all three steps, with and without the KV cache.
    let p = m.prepare(&fr, INSTRUCTION, true).unwrap();
    let greedy = ids_of(&ex(), "gpt.greedy.ids");
    for kv in [true, false] {
        let steps = generate::greedy_steps(&m, &p, &vec![0; t * nl], 0..t, kv).unwrap();
        for (s, st) in steps.iter().enumerate() {
            assert_eq!(
                st.ids,
                greedy[s * nl..(s + 1) * nl],
                "greedy step {s}, kv {kv}"
            );
            assert_close(
                &format!("greedy logits step {s}, kv {kv}"),
                &st.logits,
                &fixture_f32(&ex(), &format!("gpt.greedy.step{s}.logits")).0,
                tol,
            );
        }
    }

    // Beam search (4 beams over 100 codes) of all three steps, and teacher-forced scoring.
    let want = ids_of(&ex(), "gpt.beam4.ids");
    for kv in [true, false] {
        let mut ids = vec![0u32; t * nl];
        for s in 0..t {
            let st =
                generate::decode_step(&m, &p, &ids, s, &generate::Decoding::Beam(4), kv).unwrap();
            assert_eq!(
                st.ids,
                want[s * nl..(s + 1) * nl],
                "beam-4 step {s}, kv {kv}"
            );
            ids[s * nl..(s + 1) * nl].copy_from_slice(&st.ids);
        }
    }
    let steps: Vec<Vec<u8>> = ids
        .chunks(nl)
        .map(|c| c.iter().map(|&v| v as u8).collect())
        .collect();
    let ll = moto::pipelines::score::score_steps(&m, &fr, INSTRUCTION, &steps).unwrap();
    assert_close(
        "log-likelihood per token",
        &ll.concat(),
        &fixture_f32(&ex(), "gpt.loglik").0,
        tol,
    );

    // Policy steps: MLMP 1 (the actions-only pass) and MLMP 0 (greedy decoding of all three
    // steps, then the actions with those ids), with and without the KV cache.
    for (mlmp, kv, arm, gripper) in [
        (1u8, true, "gpt.mlmp1.arm", "gpt.mlmp1.gripper"),
        (0, true, "gpt.greedy.arm", "gpt.greedy.gripper"),
        (0, false, "gpt.greedy.arm", "gpt.greedy.gripper"),
    ] {
        let mut pol = Policy::new(
            MotoGpt::load(gpu, &variant("moto_gpt_finetuned", dtype)).unwrap(),
            PolicyOptions {
                mlmp,
                kv_cache: kv,
                ..Default::default()
            },
        )
        .unwrap();
        let st = pol.step(&fr, INSTRUCTION).unwrap();
        if mlmp == 0 {
            assert_eq!(st.latent_ids.concat(), greedy, "policy MLMP 0 ids, kv {kv}");
        }
        assert_close(
            &format!("policy MLMP {mlmp} arm, kv {kv}"),
            &st.arm,
            &fixture_f32(&ex(), arm).0,
            tol,
        );
        assert_close(
            &format!("policy MLMP {mlmp} gripper, kv {kv}"),
            &st.gripper,
            &fixture_f32(&ex(), gripper).0,
            tol,
        );
        assert_eq!(
            st.actions.len(),
            t * m.cfg.chunk_size,
            "a chunk of sequence_length x chunk_size actions"
        );
        assert!(
            st.actions.iter().all(|a| a.len() == act_dim),
            "act_dim actions"
        );
    }
}
