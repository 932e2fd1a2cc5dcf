//! f16-stored models: within 1e-2 of the f32 results and the same ids on the fixtures.

mod common;
use common::*;
use moto::checkpoint::convert::StoreDType;
use moto::image::RgbImage;
use moto::models::moto_gpt::MotoGpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::pipelines::generate;
use moto::pipelines::policy::{Policy, PolicyOptions};

#[test]
fn f16_models_match_f32_within_1e2_with_identical_ids() {
    let gpu = gpu();
    if !gpu.caps.f16 {
        eprintln!(
            "adapter without SHADER_F16: f16 folders load as f32; nothing f16-specific to check"
        );
    }
    let tok = LatentMotionTokenizer::load(
        &gpu,
        &converted_as("latent_motion_tokenizer", StoreDType::F16),
    )
    .unwrap();
    let frames: Vec<Vec<f32>> = ["f000", "f005", "f010", "f015", "f020"]
        .iter()
        .map(|f| {
            RgbImage::load(&fixtures().join(format!("inputs/calvin_2786_2850_{f}.png")))
                .unwrap()
                .preprocess(&tok.cfg.preprocess)
                .unwrap()
        })
        .collect();
    let enc = tok.encode(&frames, true).unwrap();
    let ex = "expected/tokenizer.safetensors";
    let d = enc.dump.unwrap();
    assert_close(
        "f16 MAE",
        &d.mae,
        &fixture_f32(ex, "calvin_2786_2850.mae_last_hidden_state").0,
        1e-2,
    );
    assert_close(
        "f16 vq_down",
        &d.vq_down,
        &fixture_f32(ex, "calvin_2786_2850.pairs.vq_down").0,
        1e-2,
    );
    let (want, _) = fixture_int(ex, "calvin_2786_2850.pairs.indices");
    let got: Vec<i64> = enc.ids.iter().flatten().map(|&v| v as i64).collect();
    assert_eq!(got, want, "f16 tokenizer ids");
    let recon: Vec<f32> = tok.decode(&frames[..4], &enc.ids).unwrap().concat();
    assert_close(
        "f16 decode",
        &recon,
        &fixture_f32(ex, "calvin_2786_2850.decode.recons").0,
        1e-2,
    );

    let gpt = MotoGpt::load(&gpu, &converted_as("moto_gpt_pretrained", StoreDType::F16)).unwrap();
    let ex = "expected/moto_gpt_pretrained.safetensors";
    let p = gpt
        .prepare(&frames[0], "pick up the red block", false)
        .unwrap();
    let mut ids = vec![0u32; 16];
    for s in 0..2 {
        let st = generate::greedy_step(&gpt, &p, &ids, s, true).unwrap();
        let want: Vec<u32> = fixture_int(
            ex,
            &format!("greedy.buffer_len{}.latent_motion_id_preds", s + 1),
        )
        .0
        .iter()
        .map(|&v| v as u32)
        .collect();
        assert_eq!(st.ids, want, "f16 greedy ids step {s}");
        assert_close(
            "f16 greedy logits",
            &st.logits,
            &fixture_f32(ex, &format!("greedy.buffer_len{}.step_logits", s + 1)).0,
            1e-2,
        );
        ids[s * 8..(s + 1) * 8].copy_from_slice(&st.ids);
    }
    let mut pol = Policy::new(
        MotoGpt::load(
            &gpu,
            &converted_as("moto_gpt_finetuned_calvin", StoreDType::F16),
        )
        .unwrap(),
        PolicyOptions {
            chunk: Some(8),
            binary_gripper: true,
            ..Default::default()
        },
    )
    .unwrap();
    let st = pol.step(&frames[0], "pick up the red block").unwrap();
    assert_close(
        "f16 arm",
        &st.arm,
        &fixture_f32(
            "expected/moto_gpt_finetuned_calvin.safetensors",
            "mlmp1.arm_action_preds",
        )
        .0,
        1e-2,
    );
    assert_close(
        "f16 actions",
        &st.actions.concat(),
        &fixture_f32(
            "expected/moto_gpt_finetuned_calvin.safetensors",
            "mlmp1.step_action",
        )
        .0,
        1e-2,
    );
}
