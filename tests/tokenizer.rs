//! Latent Motion Tokenizer against the official outputs in tests/fixtures/expected.

mod common;
use common::*;
use moto::image::{to_rgb8, RgbImage};
use moto::models::tokenizer::LatentMotionTokenizer;
use std::sync::{Arc, OnceLock};

const CLIP: &str = "calvin_2786_2850";
const FRAMES: [&str; 5] = ["f000", "f005", "f010", "f015", "f020"];

fn model() -> Arc<LatentMotionTokenizer> {
    static M: OnceLock<Arc<LatentMotionTokenizer>> = OnceLock::new();
    M.get_or_init(|| {
        Arc::new(
            LatentMotionTokenizer::load(&gpu(), &converted("latent_motion_tokenizer")).unwrap(),
        )
    })
    .clone()
}

fn frames() -> Vec<Vec<f32>> {
    let m = model();
    FRAMES
        .iter()
        .map(|f| {
            RgbImage::load(&fixtures().join(format!("inputs/{CLIP}_{f}.png")))
                .unwrap()
                .preprocess(&m.cfg.preprocess)
                .unwrap()
        })
        .collect()
}

#[test]
fn preprocessing_matches_torch_bit_for_bit() {
    let m = model();
    let mut p224 = m.cfg.preprocess.clone();
    p224.size = 224;
    for f in FRAMES {
        let img = RgbImage::load(&fixtures().join(format!("inputs/{CLIP}_{f}.png"))).unwrap();
        let got = img.preprocess(&m.cfg.preprocess).unwrap();
        let (want, _) = fixture_f32("expected/preprocess.safetensors", &format!("p1.{CLIP}_{f}"));
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert_eq!(got.len(), want.len());
        assert!(worst <= 1e-6, "{f}: preprocessing differs by {worst}");
        if f == "f000" {
            let got = img.preprocess(&p224).unwrap();
            let (want, _) = fixture_f32(
                "expected/preprocess.safetensors",
                &format!("p1_224.{CLIP}_{f}"),
            );
            let worst = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            assert!(worst <= 1e-6, "224 upsampling differs by {worst}");
        }
    }
}

#[test]
fn tokenize_matches_official_stage_by_stage() {
    let m = model();
    let enc = m.encode(&frames(), true).unwrap();
    let d = enc.dump.unwrap();
    let ex = "expected/tokenizer.safetensors";
    assert_close(
        "MAE last_hidden_state",
        &d.mae,
        &fixture_f32(ex, &format!("{CLIP}.mae_last_hidden_state")).0,
        1e-4,
    );
    assert_close(
        "M-Former last_hidden_state",
        &d.m_former,
        &fixture_f32(ex, &format!("{CLIP}.pairs.mformer_last_hidden_state")).0,
        1e-4,
    );
    assert_close(
        "M-Former queries",
        &d.queries,
        &fixture_f32(ex, &format!("{CLIP}.pairs.mformer_queries")).0,
        1e-4,
    );
    assert_close(
        "vq_down",
        &d.vq_down,
        &fixture_f32(ex, &format!("{CLIP}.pairs.vq_down")).0,
        1e-4,
    );
    let (want, shape) = fixture_int(ex, &format!("{CLIP}.pairs.indices"));
    let got: Vec<i64> = enc.ids.iter().flatten().map(|&v| v as i64).collect();
    assert_eq!(got, want, "motion token ids {shape:?}");
}

#[test]
fn m_former_query_only_last_layer_matches_the_full_pass_and_the_ids() {
    let m = model();
    let fr = frames();
    let ex = "expected/tokenizer.safetensors";
    let (want_ids, _) = fixture_int(ex, &format!("{CLIP}.pairs.indices"));
    let got: Vec<i64> = m
        .tokenize(&fr)
        .unwrap()
        .iter()
        .flatten()
        .map(|&v| v as i64)
        .collect();
    assert_eq!(got, want_ids, "ids of the query-only path");
    let features = m.motion_features(&fr).unwrap();
    assert_close(
        "motion features",
        &features,
        &fixture_f32(ex, &format!("{CLIP}.pairs.mformer_queries")).0,
        1e-4,
    );
    // Three frames: two pairs, so the kept rows stride by a whole sequence.
    let s = m.image_size();
    let gpu = gpu();
    let px = gpu
        .upload_f32("px", &fr[..3].concat(), &[3, m.cfg.mae.channels, s, s])
        .unwrap();
    let mut g = gpu.graph();
    let mae = m.image_encoder.forward(&mut g, &px).unwrap();
    let full = m.m_former.forward(&mut g, &mae, 3, true).unwrap();
    let fast = m.m_former.forward(&mut g, &mae, 3, false).unwrap();
    assert!(fast.last_hidden_state.is_none());
    let (a, b) = (g.read(&full.queries), g.read(&fast.queries));
    let out = g.submit().unwrap();
    let (full_q, fast_q) = (out.f32(a), out.f32(b));
    assert_close("query-only last layer", &fast_q, &full_q, 1e-5);
    let want = fixture_f32(ex, &format!("{CLIP}.pairs.mformer_queries")).0;
    assert_close("query-only queries", &fast_q, &want[..fast_q.len()], 1e-4);
    assert!(
        m.m_former
            .forward(&mut gpu.graph(), &mae, 4, false)
            .is_err(),
        "4 frames of features for 3"
    );
}

#[test]
fn decode_matches_official_in_normalized_space_and_uint8() {
    let m = model();
    let fr = frames();
    let ex = "expected/tokenizer.safetensors";
    let (ids, _) = fixture_int(ex, &format!("{CLIP}.pairs.indices"));
    let rows: Vec<Vec<u8>> = ids
        .chunks(8)
        .map(|c| c.iter().map(|&v| v as u8).collect())
        .collect();
    let recons = m.decode(&fr[..4], &rows).unwrap();
    let flat: Vec<f32> = recons.iter().flatten().copied().collect();
    assert_close(
        "decode recons",
        &flat,
        &fixture_f32(ex, &format!("{CLIP}.decode.recons")).0,
        1e-4,
    );
    let (want_u8, _) = fixture_int(ex, &format!("{CLIP}.decode.recons_uint8"));
    for (k, r) in recons.iter().enumerate() {
        let img = to_rgb8(r, &m.cfg.preprocess).unwrap();
        let n = img.data.len();
        let worst = img
            .data
            .iter()
            .zip(&want_u8[k * n..(k + 1) * n])
            .map(|(&a, &b)| (a as i64 - b).abs())
            .max()
            .unwrap();
        assert!(worst <= 1, "frame {k}: uint8 differs by {worst}");
        let png = RgbImage::load(&fixtures().join(format!("expected/png/{CLIP}_recons_k{k}.png")))
            .unwrap();
        let worst = img
            .data
            .iter()
            .zip(&png.data)
            .map(|(&a, &b)| (a as i32 - b as i32).abs())
            .max()
            .unwrap();
        assert!(worst <= 1, "frame {k}: PNG differs by {worst}");
    }
    let (fixed, _) = fixture_int(ex, "decode_fixed.ids");
    let rows: Vec<Vec<u8>> = fixed
        .chunks(8)
        .map(|c| c.iter().map(|&v| v as u8).collect())
        .collect();
    let got: Vec<f32> = m.decode(&fr[..2], &rows).unwrap().concat();
    assert_close(
        "decode fixed ids",
        &got,
        &fixture_f32(ex, "decode_fixed.recons").0,
        1e-4,
    );
}

#[test]
fn batches_give_the_same_results_as_single_pairs() {
    let m = model();
    let fr = frames();
    let all = m.tokenize(&fr).unwrap();
    for k in 0..fr.len() - 1 {
        assert_eq!(m.tokenize(&fr[k..k + 2]).unwrap()[0], all[k], "pair {k}");
    }
    let batch = m.decode(&fr[..3], &all[..3]).unwrap();
    for k in 0..3 {
        let one = m.decode(&fr[k..k + 1], &all[k..k + 1]).unwrap();
        assert_close(&format!("decode {k} alone"), &one[0], &batch[k], 1e-6);
    }
}

#[test]
fn bad_inputs_are_clear_errors() {
    let m = model();
    let fr = frames();
    let e = m.tokenize(&fr[..1]).unwrap_err().to_string();
    assert!(e.contains("at least two frames"), "{e}");
    let e = m
        .tokenize(&[fr[0].clone(), vec![0.0; 10]])
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 1 has 10 values"), "{e}");
    let e = m
        .decode(&fr[..1], &[vec![3, 200, 0, 0, 0, 0, 0, 0]])
        .unwrap_err()
        .to_string();
    assert!(e.contains("id 200") && e.contains("out of range"), "{e}");
    let e = m
        .decode(&fr[..1], &[vec![1, 2, 3]])
        .unwrap_err()
        .to_string();
    assert!(e.contains("3 ids"), "{e}");
    let e = LatentMotionTokenizer::load(&gpu(), &converted("moto_gpt_pretrained"))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("not a latent motion tokenizer"), "{e}");
}
