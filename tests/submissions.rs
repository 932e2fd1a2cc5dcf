//! A forward is one submission: tokenizing a clip, decoding frames, a policy step (MLMP 1 and 0,
//! latent decoding included), greedy decoding of both steps and a beam-search or sampling step
//! each submit once.
//! (Its own test binary: the submission counter is per device; the tests here take turns.)

mod common;
use common::*;
use moto::models::moto_gpt::MotoGpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::pipelines::generate::{self, Decoding};
use moto::pipelines::policy::{Policy, PolicyOptions};

/// The counters and the profiling switch are per device: one test at a time.
static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn count(f: impl FnOnce()) -> u64 {
    let g = gpu();
    let before = g.submissions();
    f();
    g.submissions() - before
}

#[test]
fn forwards_are_single_submissions() {
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let gpu = gpu();
    let tok = LatentMotionTokenizer::load(&gpu, &converted("latent_motion_tokenizer")).unwrap();
    let s = tok.image_size();
    let frames: Vec<Vec<f32>> = (0..4).map(|i| rand_vec(3 * s * s, i)).collect();
    let ids = tok.tokenize(&frames).unwrap();
    assert_eq!(
        count(|| drop(tok.tokenize(&frames).unwrap())),
        1,
        "tokenize"
    );
    assert_eq!(
        count(|| drop(tok.decode(&frames[..3], &ids).unwrap())),
        1,
        "decode"
    );
    for mlmp in [1u8, 0] {
        let pol = Policy::new(
            MotoGpt::load(&gpu, &converted("moto_gpt_finetuned_rt1")).unwrap(),
            PolicyOptions {
                mlmp,
                ..Default::default()
            },
        )
        .unwrap();
        pol.warm_up().unwrap();
        let mut ep = Default::default();
        pol.step_in(&mut ep, &frames[0], "pick up the red block")
            .unwrap(); // fills the T5 cache
        assert_eq!(
            count(|| drop(
                pol.step_in(&mut ep, &frames[1], "pick up the red block")
                    .unwrap()
            )),
            1,
            "policy step MLMP {mlmp}"
        );
    }
    let gpt = MotoGpt::load(&gpu, &converted("moto_gpt_pretrained")).unwrap();
    let p = gpt
        .prepare(&frames[0], "pick up the red block", false)
        .unwrap();
    for kv in [true, false] {
        assert_eq!(
            count(|| drop(generate::greedy_steps(&gpt, &p, &[0; 16], 0..2, kv).unwrap())),
            1,
            "greedy decoding, kv {kv}"
        );
        // Beam search and sampling pick candidates on the GPU: one submission per step too.
        let sample = Decoding::Sample {
            beams: 2,
            temperature: 1.0,
            top_k: 5,
            top_p: 0.9,
            seed: 1,
        };
        for d in [Decoding::Beam(3), sample] {
            assert_eq!(
                count(|| drop(generate::decode_step(&gpt, &p, &[0; 16], 0, &d, kv).unwrap())),
                1,
                "{d:?}, kv {kv}"
            );
        }
    }
}

#[test]
fn a_forward_run_again_reuses_its_bind_groups_and_matches_the_fixtures() {
    // Not the poisoned test device: there every activation is a fresh buffer. Here the pool
    // hands a forward run again the same buffers, so it finds its bind groups cached; the
    // parameters of each dispatch still come from its own arena window.
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    let tok = LatentMotionTokenizer::load(&gpu, &converted("latent_motion_tokenizer")).unwrap();
    let gpt = MotoGpt::load(&gpu, &converted("moto_gpt_pretrained")).unwrap();
    let frame = clip_frames(&gpt.cfg.preprocess, &["f000"]).remove(0);
    let p = gpt.prepare(&frame, INSTR, true).unwrap();
    let ex = "expected/moto_gpt_finetuned_rt1.safetensors";
    let policies: Vec<(Policy, &str)> = [(1u8, "mlmp1"), (0, "mlmp0")]
        .into_iter()
        .map(|(mlmp, key)| {
            (
                Policy::new(
                    MotoGpt::load(&gpu, &converted("moto_gpt_finetuned_rt1")).unwrap(),
                    PolicyOptions {
                        chunk: Some(5),
                        mlmp,
                        ..Default::default()
                    },
                )
                .unwrap(),
                key,
            )
        })
        .collect();
    let policy_frame = clip_frames(&policies[0].0.gpt.cfg.preprocess, &["f000"]).remove(0);
    for run in 0..3 {
        let (b0, d0) = (gpu.bind_groups(), gpu.dispatched());
        check_tokenizer_fixture(&tok, 1e-4, &format!("tokenizer, run {run}"));
        for kv in [true, false] {
            check_greedy_fixture(&gpt, &p, kv, 1e-4, &format!("greedy, kv {kv}, run {run}"));
        }
        for (pol, key) in &policies {
            let st = pol
                .step_in(&mut Default::default(), &policy_frame, INSTR)
                .unwrap();
            assert_close(
                &format!("policy {key} actions, run {run}"),
                &st.actions.concat(),
                &fixture_f32(ex, &format!("{key}.step_action")).0,
                1e-4,
            );
        }
        let (b1, d1) = (gpu.bind_groups(), gpu.dispatched());
        let (created, reused, dispatches) =
            (b1.created - b0.created, b1.reused - b0.reused, d1 - d0);
        eprintln!(
            "run {run}: {dispatches} dispatches, {created} bind groups created, {reused} reused"
        );
        assert_eq!(created + reused, dispatches, "one bind group per dispatch");
        if run == 2 && b1.caching {
            // Once the pools hold every buffer the forwards need (the second run may still
            // create some, which shifts the lowest-first order), nothing misses: activations
            // and per-call inputs (frames, ids, masks) come back in the same buffers.
            assert_eq!(
                created, 0,
                "run {run}: {created} of {dispatches} bind groups created again"
            );
        }
    }
    // A dropped model's groups go with it (they would keep its weights alive); groups that
    // bind only pooled activations stay.
    let before = gpu.bind_groups().cached;
    drop((tok, gpt, p, policies));
    let after = gpu.bind_groups().cached;
    eprintln!("cached bind groups: {before} with the models, {after} after dropping them");
    assert!(
        after * 4 < before || !gpu.bind_groups().caching,
        "{after} of {before} cached bind groups outlived their models"
    );
}

#[test]
fn weights_submitted_in_small_flushes_while_loading_match_the_fixtures() {
    // Uploads are submitted every few KiB here (every 256 MiB by default), without waiting:
    // the models that load that way still match.
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    gpu.set_upload_flush(16 << 10);
    let tok = LatentMotionTokenizer::load(&gpu, &converted("latent_motion_tokenizer")).unwrap();
    let pol = Policy::new(
        MotoGpt::load(&gpu, &converted("moto_gpt_finetuned_rt1")).unwrap(),
        PolicyOptions {
            chunk: Some(5),
            ..Default::default()
        },
    )
    .unwrap();
    let flushes = gpu.upload_flushes();
    assert!(flushes >= 20, "{flushes} flushes");
    check_tokenizer_fixture(&tok, 1e-4, "tokenizer loaded in flushes");
    let frame = clip_frames(&pol.gpt.cfg.preprocess, &["f000"]).remove(0);
    let st = pol.step_in(&mut Default::default(), &frame, INSTR).unwrap();
    let ex = "expected/moto_gpt_finetuned_rt1.safetensors";
    assert_close(
        "policy loaded in flushes",
        &st.actions.concat(),
        &fixture_f32(ex, "mlmp1.step_action").0,
        1e-4,
    );
}

#[test]
fn an_input_freed_while_a_graph_is_recorded_keeps_its_data_until_that_graph_runs() {
    // Per-call inputs are written before the next submission (staged copies run first in
    // it, as queue.write_buffer would): reused for a new input while a graph that binds it is still being recorded,
    // that graph would read the new input instead of its own.
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    let n = 1000; // a size class of its own here (1024 floats)
    let (ones, twos) = (vec![1.0f32; n], vec![2.0f32; n]);
    let mut g = gpu.graph();
    let a = gpu.input_f32("a", &ones, &[n]).unwrap();
    let y = moto::ops::elementwise::scale(&mut g, &a, 3.0).unwrap();
    let h = g.read(&y);
    drop((a, y)); // freed while g is open
    let b = gpu.input_f32("b", &twos, &[n]).unwrap(); // must not take a's buffer
    let mut g2 = gpu.graph();
    let y2 = moto::ops::elementwise::scale(&mut g2, &b, 3.0).unwrap();
    let h2 = g2.read(&y2);
    let all = |v: Vec<f32>, want: f32| v.len() == n && v.iter().all(|&x| x == want);
    assert!(
        all(g.submit().unwrap().f32(h), 3.0),
        "the first graph read a later input"
    );
    assert!(
        all(g2.submit().unwrap().f32(h2), 6.0),
        "the second graph's input"
    );
    // Once no graph that was open at the free is left, the buffer serves the next input, and a
    // call made again finds its bind group.
    drop((b, y2));
    let run = |v: &[f32]| {
        let mut g = gpu.graph();
        let x = gpu.input_f32("x", v, &[n]).unwrap();
        let y = moto::ops::elementwise::scale(&mut g, &x, 3.0).unwrap();
        let h = g.read(&y);
        g.submit().unwrap().f32(h)
    };
    assert!(all(run(&ones), 3.0));
    let before = gpu.bind_groups();
    assert!(
        all(run(&twos), 6.0),
        "a reused input buffer holds the new input"
    );
    let after = gpu.bind_groups();
    let want = if before.caching { (0, 1) } else { (1, 0) }; // MOTO_NO_BIND_CACHE: made anew
    assert_eq!(
        (after.created - before.created, after.reused - before.reused),
        want,
        "the call made again binds the same buffers"
    );
}

#[test]
fn staged_inputs_of_every_size_land_in_order_and_reuse_their_staging_memory() {
    // Inputs and kernel parameters are copied from mapped staging chunks (1 MiB) that are
    // mapped again after their submission; an input over a chunk goes through
    // queue.write_buffer. One submission here stages several chunks' worth: an input past a
    // chunk, inputs that do not fit the rest of the current chunk, and a buffer written twice.
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    let sizes = [3usize, 1000, 200_000, 300_000, 150_000, 70_001]; // floats: 12 B to 1.2 MB
    let round = |seed: u64| {
        let data: Vec<Vec<f32>> = sizes
            .iter()
            .enumerate()
            .map(|(i, &n)| rand_vec(n, seed * 10 + i as u64))
            .collect();
        // Written, then freed with no graph open: the next input of its size class takes the
        // same buffer, and its copy must land after the first one.
        drop(
            gpu.input_f32("overwritten", &vec![9.0f32; sizes[1]], &[sizes[1]])
                .unwrap(),
        );
        let mut g = gpu.graph();
        let inputs: Vec<_> = data
            .iter()
            .map(|d| gpu.input_f32("x", d, &[d.len()]).unwrap())
            .collect();
        let scaled: Vec<_> = inputs
            .iter()
            .map(|x| moto::ops::elementwise::scale(&mut g, x, 2.0).unwrap())
            .collect();
        let reads: Vec<_> = inputs.iter().chain(&scaled).map(|t| g.read(t)).collect();
        let out = g.submit().unwrap();
        for (i, d) in data.iter().enumerate() {
            assert_eq!(
                &out.f32(reads[i]),
                d,
                "seed {seed}: input {i} ({} floats) read back",
                d.len()
            );
            let twice: Vec<f32> = d.iter().map(|v| v * 2.0).collect();
            assert_eq!(
                out.f32(reads[sizes.len() + i]),
                twice,
                "seed {seed}: input {i} scaled"
            );
        }
    };
    round(1);
    round(2);
    let made = gpu.staging_chunks();
    assert!(
        made >= 2,
        "one submission staged {made} chunk(s) for more than 1 MiB of small inputs"
    );
    for seed in 3..6 {
        round(seed);
    }
    assert_eq!(
        gpu.staging_chunks(),
        made,
        "steady rounds made staging chunks of their own"
    );
}

#[test]
fn a_destroyed_device_fails_every_later_call_as_lost() {
    // Its own device: destroyed under a loaded policy, every later step and load must return
    // DeviceLost (not a validation error of some buffer, and no panic).
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    let dir = converted("moto_gpt_finetuned_rt1");
    let pol = Policy::new(MotoGpt::load(&gpu, &dir).unwrap(), PolicyOptions::default()).unwrap();
    let s = pol.gpt.image_size();
    let frame = rand_vec(3 * s * s, 7);
    let mut ep = Default::default();
    pol.step_in(&mut ep, &frame, "pick up the red block")
        .unwrap();
    gpu.device.destroy();
    for call in 0..2 {
        let e = pol.step_in(&mut ep, &frame, "pick up the red block").err();
        assert!(
            matches!(e, Some(moto::Error::DeviceLost(_))),
            "step {call} after the device was destroyed: {e:?}"
        );
    }
    let e = MotoGpt::load(&gpu, &dir).err();
    assert!(
        matches!(e, Some(moto::Error::DeviceLost(_))),
        "a load after the device was destroyed: {e:?}"
    );
}

#[test]
fn census_counts_dispatches_and_profiles_submissions_made_inside_a_pipeline() {
    // What `moto bench` reports per stage: dispatches over one call, and kernel times of every
    // submission the call makes while `Gpu::profiled` is on, with unchanged outputs.
    let _turn = TURN.lock().unwrap_or_else(|p| p.into_inner());
    let gpu = gpu();
    let gpt = MotoGpt::load(&gpu, &converted("moto_gpt_pretrained")).unwrap();
    let frame = rand_vec(3 * gpt.image_size() * gpt.image_size(), 5);
    let p = gpt.prepare(&frame, "pick up the red block", false).unwrap();
    let mut g = gpu.graph();
    let idt = gpt.upload_ids(&[0; 16]).unwrap();
    generate::greedy_steps_in(&gpt, &mut g, &p, &idt, 0..2, true).unwrap();
    let recorded = g.dispatch_count() as u64;
    drop(g);
    let plain = generate::greedy_steps(&gpt, &p, &[0; 16], 0..2, true).unwrap();
    let before = gpu.dispatched();
    let (profiled, times) = gpu
        .profiled(|| generate::greedy_steps(&gpt, &p, &[0; 16], 0..2, true))
        .unwrap();
    assert_eq!(
        gpu.dispatched() - before,
        recorded,
        "dispatches of one greedy decode"
    );
    assert_eq!(times.len() as u64, recorded, "one kernel time per dispatch");
    assert!(times.iter().all(|t| t.ms >= 0.0 && t.ms.is_finite()));
    assert!(times.iter().any(|t| t.label.starts_with("matmul")));
    for (a, b) in plain.iter().zip(&profiled) {
        assert_eq!(a.ids, b.ids);
        assert_eq!(a.logits, b.logits);
    }
    // Profiling is off again afterwards, also when the profiled call fails.
    assert!(!gpu.is_profiling());
    assert!(gpu
        .profiled(|| generate::greedy_steps(&gpt, &p, &[9999; 16], 0..2, true))
        .is_err());
    assert!(!gpu.is_profiling());
}

#[test]
fn held_memory_counts_a_models_weights_until_it_is_dropped() {
    // `moto bench` reports weights + pool as the GPU memory in use: a dropped model's weights
    // must leave that count (they did not while it counted every upload ever made).
    let gpu = moto::Gpu::new(&moto::GpuOptions::default()).unwrap();
    let before = gpu.held_bytes();
    let dir = converted("latent_motion_tokenizer");
    let tok = LatentMotionTokenizer::load(&gpu, &dir).unwrap();
    let held = gpu.held_bytes() - before;
    // At least every weight byte of the file (packed as f32, padded, plus derived tables).
    let file = std::fs::metadata(dir.join("model.safetensors"))
        .unwrap()
        .len();
    assert!(
        held as f64 >= 0.9 * file as f64,
        "{held} bytes held for a {file}-byte model"
    );
    check_tokenizer_fixture(&tok, 1e-4, "tokenizer whose memory is counted");
    drop(tok);
    assert_eq!(
        gpu.held_bytes(),
        before,
        "the dropped tokenizer's weights are still counted"
    );
}
