//! T5, Moto-GPT, decoding, scoring and the policy against the official fixtures.

mod common;
use common::*;
use moto::image::RgbImage;
use moto::models::moto_gpt::MotoGpt;
use moto::models::text::TextTokenizer;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::pipelines::generate::{self, Decoding};
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::pipelines::score;
use std::sync::{Arc, OnceLock};

fn gpt(model: &str) -> Arc<MotoGpt> {
    use std::collections::HashMap;
    use std::sync::Mutex;
    static M: OnceLock<Mutex<HashMap<String, Arc<MotoGpt>>>> = OnceLock::new();
    let mut m = M.get_or_init(Default::default).lock().unwrap();
    m.entry(model.into())
        .or_insert_with(|| Arc::new(MotoGpt::load(&gpu(), &converted(model)).unwrap()))
        .clone()
}

fn frame(m: &MotoGpt, f: &str) -> Vec<f32> {
    RgbImage::load(&fixtures().join(format!("inputs/{CLIP}_{f}.png")))
        .unwrap()
        .preprocess(&m.cfg.preprocess)
        .unwrap()
}

#[test]
fn t5_tokens_and_encoder_match_including_padded_batches() {
    let dir = converted("moto_gpt_pretrained");
    let text = TextTokenizer::load(&dir.join("tokenizer.json")).unwrap();
    let tokens: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixtures().join("expected/t5_tokens.json")).unwrap())
            .unwrap();
    for t in tokens.as_array().unwrap() {
        let want: Vec<u32> = t["ids"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as u32)
            .collect();
        assert_eq!(
            text.encode(t["text"].as_str().unwrap()).unwrap(),
            want,
            "{}",
            t["text"]
        );
    }
    let instr = [
        "pick up the red block",
        "move the light switch to turn on the yellow light",
    ];
    let m = gpt("moto_gpt_pretrained");
    let ex = "expected/t5.safetensors";
    for (i, s) in instr.iter().enumerate() {
        let b = text.encode_batch(&[s]).unwrap();
        assert_eq!(b.ids, ids_of(ex, &format!("single.{i}.input_ids")));
        let mut g = m.gpu.graph();
        let y = m
            .model_lang
            .forward(&mut g, &b.ids, &b.mask, 1, b.len)
            .unwrap();
        let h = g.read(&y);
        assert_close(
            &format!("T5 single {i}"),
            &g.submit().unwrap().f32(h),
            &fixture_f32(ex, &format!("single.{i}.last_hidden_state")).0,
            1e-4,
        );
    }
    let b = text.encode_batch(&instr).unwrap();
    assert_eq!(b.ids, ids_of(ex, "batch2.input_ids"));
    assert_eq!(b.mask, ids_of(ex, "batch2.attention_mask"));
    let mut g = m.gpu.graph();
    let y = m
        .model_lang
        .forward(&mut g, &b.ids, &b.mask, 2, b.len)
        .unwrap();
    let h = g.read(&y);
    assert_close(
        "T5 padded batch",
        &g.submit().unwrap().f32(h),
        &fixture_f32(ex, "batch2.last_hidden_state").0,
        1e-4,
    );
    assert!(text
        .encode("   ")
        .unwrap_err()
        .to_string()
        .contains("empty"));
}

#[test]
fn pretrained_teacher_forcing_matches() {
    let m = gpt("moto_gpt_pretrained");
    let ex = "expected/moto_gpt_pretrained.safetensors";
    let p = m.prepare(&frame(&m, "f000"), INSTR, false).unwrap();
    let ids = ids_of(ex, "inputs.latent_motion_ids");
    let out = generate::full_forward(&m, &p, &ids, true).unwrap();
    assert_close(
        "stacked inputs",
        &out.stacked,
        &fixture_f32(ex, "tf.stacked_inputs").0,
        1e-4,
    );
    assert_eq!(
        out.mask,
        ids_of(ex, "tf.stacked_attention_mask"),
        "attention mask"
    );
    assert_close(
        "GPT last hidden state",
        &out.hidden,
        &fixture_f32(ex, "tf.gpt_last_hidden_state").0,
        1e-4,
    );
    assert_close(
        "latent logits",
        &out.latent_logits,
        &fixture_f32(ex, "tf.latent_motion_logits").0,
        1e-4,
    );
    let steps: Vec<Vec<u8>> = ids
        .chunks(8)
        .map(|c| c.iter().map(|&v| v as u8).collect())
        .collect();
    let ll = score::score_steps(&m, &frame(&m, "f000"), INSTR, &steps).unwrap();
    assert_close(
        "log-likelihood per token",
        &ll.concat(),
        &fixture_f32(ex, "tf.loglik_per_token").0,
        1e-4,
    );
    let per_step: Vec<f32> = ll.iter().map(|r| r.iter().sum()).collect();
    assert_close(
        "log-likelihood per step",
        &per_step,
        &fixture_f32(ex, "tf.loglik_per_step").0,
        1e-4,
    );
}

#[test]
fn a_last_layer_over_the_read_rows_only_matches_the_full_pass() {
    let m = gpt("moto_gpt_pretrained");
    let p = m.prepare(&frame(&m, "f000"), INSTR, false).unwrap();
    let (n, h) = (p.layout.n, m.cfg.hidden_size);
    let idt = m
        .upload_ids(&vec![3; p.layout.steps * m.cfg.per_latent_motion_len])
        .unwrap();
    let mut g = m.gpu.graph();
    let x = m.assemble(&mut g, &p, &idt, 1, n).unwrap();
    let (kv_full, kv_keep) = (
        m.kv_state(&g, &p, 1).unwrap(),
        m.kv_state(&g, &p, 1).unwrap(),
    );
    let full = m.forward_rows(&mut g, &p, &kv_full, &x, 0, n).unwrap();
    // An awkward count, from the middle of a step, and a single row (decoding's prefix).
    let keeps = [7, 1];
    let parts: Vec<_> = keeps
        .iter()
        .map(|&k| {
            m.forward_rows_keep(&mut g, &p, &kv_keep, &x, 0, n, k)
                .unwrap()
        })
        .collect();
    let hf = g.read(&full);
    let hp: Vec<_> = parts.iter().map(|t| g.read(t)).collect();
    let kvs = (
        g.read(&kv_full.qkv[kv_full.qkv.len() - 1]),
        g.read(&kv_keep.qkv[kv_keep.qkv.len() - 1]),
    );
    let out = g.submit().unwrap();
    let f = out.f32(hf);
    for (&k, &hk) in keeps.iter().zip(&hp) {
        assert_close(
            &format!("last {k} rows"),
            &out.f32(hk),
            &f[(n - k) * h..],
            1e-5,
        );
    }
    assert_close(
        "last layer's keys and values",
        &out.f32(kvs.1),
        &out.f32(kvs.0),
        1e-6,
    );
    for bad in [0, n + 1] {
        assert!(
            m.forward_rows_keep(&mut m.gpu.graph(), &p, &kv_keep, &x, 0, n, bad)
                .is_err(),
            "keep {bad}"
        );
    }
}

#[test]
fn greedy_and_beam_ids_match_and_kv_cache_equals_full_recompute() {
    let m = gpt("moto_gpt_pretrained");
    let ex = "expected/moto_gpt_pretrained.safetensors";
    let p = m.prepare(&frame(&m, "f000"), INSTR, false).unwrap();
    for kv in [true, false] {
        check_greedy_fixture(&m, &p, kv, 1e-4, &format!("kv {kv}"));
        // Both steps in one submission (the KV cache carried from step 1 into step 2).
        let both = generate::greedy_steps(&m, &p, &[0; 16], 0..2, kv).unwrap();
        for (s, st) in both.iter().enumerate() {
            assert_eq!(
                st.ids,
                ids_of(
                    ex,
                    &format!("greedy.buffer_len{}.latent_motion_id_preds", s + 1)
                ),
                "greedy_steps step {s}, kv {kv}"
            );
            assert_close(
                "greedy_steps logits",
                &st.logits,
                &fixture_f32(ex, &format!("greedy.buffer_len{}.step_logits", s + 1)).0,
                1e-4,
            );
        }
        let mut ids = vec![0u32; 16];
        for s in 0..2 {
            let st = generate::decode_step(&m, &p, &ids, s, &Decoding::Beam(3), kv).unwrap();
            assert_eq!(
                st.ids,
                ids_of(
                    ex,
                    &format!("beam3.buffer_len{}.latent_motion_id_preds", s + 1)
                ),
                "beam step {s}, kv {kv}"
            );
            ids[s * 8..(s + 1) * 8].copy_from_slice(&st.ids);
        }
    }
}

#[test]
fn sampling_is_reproducible_per_seed() {
    let m = gpt("moto_gpt_pretrained");
    let p = m.prepare(&frame(&m, "f000"), INSTR, false).unwrap();
    let d = |seed| Decoding::Sample {
        beams: 1,
        temperature: 1.5,
        top_k: 0,
        top_p: 1.0,
        seed,
    };
    let a = generate::decode_step(&m, &p, &[0; 16], 0, &d(7), true)
        .unwrap()
        .ids;
    let b = generate::decode_step(&m, &p, &[0; 16], 0, &d(7), false)
        .unwrap()
        .ids;
    assert_eq!(a, b, "same seed, with and without the KV cache");
    let others: Vec<Vec<u32>> = (8..12)
        .map(|s| {
            generate::decode_step(&m, &p, &[0; 16], 0, &d(s), true)
                .unwrap()
                .ids
        })
        .collect();
    assert!(
        others.iter().any(|o| *o != a),
        "different seeds should give different ids"
    );
    let topk = Decoding::Sample {
        beams: 2,
        temperature: 1.0,
        top_k: 5,
        top_p: 0.9,
        seed: 3,
    };
    let x = generate::decode_step(&m, &p, &[0; 16], 0, &topk, true)
        .unwrap()
        .ids;
    assert_eq!(
        x,
        generate::decode_step(&m, &p, &[0; 16], 0, &topk, true)
            .unwrap()
            .ids
    );
}

fn policy_case(model: &str, test_chunk: usize, binary: bool) {
    let ex = format!("expected/{model}.safetensors");
    let m = gpt(model);
    let fr = frame(&m, "f000");
    assert_eq!(
        m.text.encode(INSTR).unwrap(),
        ids_of(&ex, "inputs.language")
    );
    // MLMP 1: one pass.
    let p = m.prepare(&fr, INSTR, false).unwrap();
    let out = generate::full_forward(&m, &p, &[0; 16], true).unwrap();
    assert_eq!(
        out.mask,
        ids_of(&ex, "mlmp1.stacked_attention_mask"),
        "{model} mask MLMP 1"
    );
    assert_close(
        "stacked inputs",
        &out.stacked,
        &fixture_f32(&ex, "mlmp1.stacked_inputs").0,
        1e-4,
    );
    assert_close(
        "hidden",
        &out.hidden,
        &fixture_f32(&ex, "mlmp1.gpt_last_hidden_state").0,
        1e-4,
    );
    assert_close(
        "arm MLMP 1",
        &out.arm,
        &fixture_f32(&ex, "mlmp1.arm_action_preds").0,
        1e-4,
    );
    assert_close(
        "gripper MLMP 1",
        &out.gripper,
        &fixture_f32(&ex, "mlmp1.gripper_action_preds").0,
        1e-4,
    );
    for (mlmp, key) in [(1u8, "mlmp1"), (0, "mlmp0")] {
        let mut pol = Policy::new(
            MotoGpt::load(&gpu(), &converted(model)).unwrap(),
            PolicyOptions {
                chunk: Some(test_chunk),
                mlmp,
                binary_gripper: binary,
                ..Default::default()
            },
        )
        .unwrap();
        let st = pol.step(&fr, INSTR).unwrap();
        if mlmp == 1 {
            // The policy's MLMP 1 pass leaves the latent slots out; the full pass agrees, to the
            // rounding of kernels that may differ with the row counts (GPU choices: split-K at
            // 1–16 rows sums K in another order than the tiled kernel; 1.1e-6 measured).
            assert_close("actions-only vs full arm", &st.arm, &out.arm, 1e-5);
            assert_close(
                "actions-only vs full gripper",
                &st.gripper,
                &out.gripper,
                1e-5,
            );
        }
        assert_close(
            &format!("{model} {key} step actions"),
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
                    )
                );
                assert_close(
                    "MLMP 0 logits",
                    &st.latent_logits[s],
                    &fixture_f32(&ex, &format!("mlmp0.buffer_len{}.step_logits", s + 1)).0,
                    1e-4,
                );
            }
            assert_close(
                "arm MLMP 0",
                &st.arm,
                &fixture_f32(&ex, "mlmp0.arm_action_preds").0,
                1e-4,
            );
            assert_close(
                "gripper MLMP 0",
                &st.gripper,
                &fixture_f32(&ex, "mlmp0.gripper_action_preds").0,
                1e-4,
            );
            // The KV-cache step reads the action rows decoding computed; the official flow
            // (full recompute, then a full pass) must give the same ids and actions.
            let mut full = Policy::new(
                MotoGpt::load(&gpu(), &converted(model)).unwrap(),
                PolicyOptions {
                    chunk: Some(test_chunk),
                    mlmp,
                    binary_gripper: binary,
                    kv_cache: false,
                    ..Default::default()
                },
            )
            .unwrap();
            let sf = full.step(&fr, INSTR).unwrap();
            assert_eq!(
                sf.latent_ids, st.latent_ids,
                "{model} MLMP 0 ids, KV cache vs full recompute"
            );
            assert_close(
                "MLMP 0 arm, decoding rows vs full pass",
                &st.arm,
                &sf.arm,
                1e-5,
            );
            assert_close(
                "MLMP 0 gripper, decoding rows vs full pass",
                &st.gripper,
                &sf.gripper,
                1e-5,
            );
            let p0 = m.prepare(&fr, INSTR, true).unwrap();
            let o0 = generate::full_forward(&m, &p0, &[0; 16], true).unwrap();
            assert_eq!(
                o0.mask,
                ids_of(&ex, "mlmp0.stacked_attention_mask"),
                "{model} mask MLMP 0"
            );
        }
    }
    // Temporal ensemble over three calls.
    let mut pol = Policy::new(
        MotoGpt::load(&gpu(), &converted(model)).unwrap(),
        PolicyOptions {
            chunk: Some(test_chunk),
            mlmp: 1,
            binary_gripper: binary,
            temporal_ensemble: true,
            ..Default::default()
        },
    )
    .unwrap();
    pol.reset();
    let (want_chunks, _) = fixture_f32(&ex, "temporal_ensemble.chunks");
    let want_actions: Vec<f64> = {
        let bytes = std::fs::read(fixtures().join(&ex)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        bytemuck::pod_collect_to_vec(st.tensor("temporal_ensemble.actions").unwrap().data())
    };
    for (k, f) in ["f000", "f005", "f010"].iter().enumerate() {
        let st = pol.step(&frame(&m, f), INSTR).unwrap();
        let raw: Vec<f32> = (0..test_chunk)
            .flat_map(|i| {
                let mut a = st.arm[i * 6..(i + 1) * 6].to_vec();
                a.push(st.gripper[i]);
                a
            })
            .collect();
        assert_close(
            &format!("ensemble chunk {k}"),
            &raw,
            &want_chunks[k * test_chunk * 7..(k + 1) * test_chunk * 7],
            1e-4,
        );
        let got = st.ensembled.unwrap();
        let want = &want_actions[k * 7..(k + 1) * 7];
        let scale = want.iter().fold(0f64, |a, b| a.max(b.abs()));
        let err = got
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max)
            / scale;
        assert!(err < 1e-4, "ensemble action {k}: {got:?} vs {want:?}");
    }
}

#[test]
fn policy_rt1_chunk3_matches() {
    policy_case("moto_gpt_finetuned_rt1", 5, false);
}

#[test]
fn policy_calvin_chunk5_matches() {
    policy_case("moto_gpt_finetuned_calvin", 8, true);
}

#[test]
fn warming_up_for_an_instruction_leaves_its_first_step_nothing_to_build() {
    // A device of its own: pipelines are cached per device, and other tests build theirs.
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    for mlmp in [1u8, 0] {
        let pol = Policy::new(
            MotoGpt::load(&gpu, &converted("moto_gpt_finetuned_rt1")).unwrap(),
            PolicyOptions {
                mlmp,
                ..Default::default()
            },
        )
        .unwrap();
        let fr = frame(&pol.gpt, "f000");
        let before = gpu.pipeline_count();
        pol.warm_up_for(&[INSTR, INSTR]).unwrap();
        let warmed = gpu.pipeline_count();
        assert!(
            mlmp == 0 || warmed > before,
            "the warm-up built the step's kernels"
        );
        let st = pol.step_in(&mut Default::default(), &fr, INSTR).unwrap();
        assert_eq!(
            gpu.pipeline_count(),
            warmed,
            "MLMP {mlmp}: the first step after the warm-up built kernels"
        );
        assert!(st.actions.iter().flatten().all(|v| v.is_finite()));
    }
}

#[test]
fn generation_flow_matches_greedy_and_beam() {
    let g = gpt("moto_gpt_pretrained");
    let tok = LatentMotionTokenizer::load(&gpu(), &converted("latent_motion_tokenizer")).unwrap();
    let f0 = frame(&g, "f000");
    let ex = "expected/generation.safetensors";
    for (name, d) in [("greedy", Decoding::Greedy), ("beam5", Decoding::Beam(5))] {
        let out = generate::generate(&g, &tok, &f0, INSTR, 4, &d, true, |_| {}).unwrap();
        let ids: Vec<u32> = out
            .iter()
            .flat_map(|o| o.ids.iter().map(|&v| v as u32))
            .collect();
        assert_eq!(
            ids,
            ids_of(ex, &format!("{name}.latent_motion_ids")),
            "{name} ids"
        );
        let frames: Vec<f32> = out.iter().flat_map(|o| o.frame.clone()).collect();
        assert_close(
            &format!("{name} frames"),
            &frames,
            &fixture_f32(ex, &format!("{name}.frames")).0,
            1e-4,
        );
    }
}

#[test]
fn gpt_errors() {
    let m = gpt("moto_gpt_pretrained");
    let fr = frame(&m, "f000");
    assert!(m
        .prepare(&fr, "", false)
        .unwrap_err()
        .to_string()
        .contains("empty"));
    let long = "pick up the red block ".repeat(300);
    let e = m.prepare(&fr, &long, false).unwrap_err().to_string();
    assert!(e.contains("over the model's 1024"), "{e}");
    let e = Policy::new(
        MotoGpt::load(&gpu(), &converted("moto_gpt_pretrained")).unwrap(),
        PolicyOptions::default(),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("pre-trained"), "{e}");
    let p = m.prepare(&fr, INSTR, false).unwrap();
    let e = generate::full_forward(&m, &p, &[200; 16], false)
        .unwrap_err()
        .to_string();
    assert!(e.contains("out of range"), "{e}");
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("gpt");
    std::fs::create_dir_all(&copy).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(converted("moto_gpt_pretrained").join(f), copy.join(f)).unwrap();
    }
    let e = MotoGpt::load(&gpu(), &copy).err().unwrap().to_string();
    assert!(e.contains("tokenizer.json is missing"), "{e}");
}
