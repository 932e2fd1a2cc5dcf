//! The `moto` binary end to end on the fixture tokenizer: outputs, JSON shape, dumps, and
//! errors that exit non-zero without writing anything.

mod common;
use common::*;
use std::path::Path;
use std::process::Command;

/// The `moto` binary with a runtime folder for Mesa.
fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_moto"))
        .args(args)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .output()
        .unwrap()
}

fn moto(args: &[&str]) -> (bool, String, String) {
    let out = run(args);
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// A GPT benchmark whose shipped tokenizer is not found fails at once, naming MOTO_WEIGHTS.
#[test]
fn bench_without_the_shipped_weights_fails_first() {
    let tmp = tempfile::tempdir().unwrap();
    for args in [&["bench", "gpt"][..], &["bench"][..]] {
        let out = Command::new(env!("CARGO_BIN_EXE_moto"))
            .args(args)
            .env("XDG_RUNTIME_DIR", std::env::temp_dir())
            .env("MOTO_WEIGHTS", tmp.path())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains("MOTO_WEIGHTS") && err.contains("tokenizer.json"),
            "{args:?}: {err}"
        );
        assert!(
            out.stdout.is_empty(),
            "{args:?} printed rows before failing"
        );
    }
}

fn input(f: &str) -> String {
    fixtures()
        .join("inputs")
        .join(format!("calvin_2786_2850_{f}.png"))
        .display()
        .to_string()
}

#[test]
fn tokenize_decode_imitate_from_the_command_line() {
    let model = converted("latent_motion_tokenizer").display().to_string();
    let tmp = tempfile::tempdir().unwrap();
    let inputs = fixtures().join("inputs").display().to_string();
    let dump = tmp.path().join("dump.safetensors");
    let (ok, out, err) = moto(&[
        "tokenize",
        "--model",
        &model,
        "--json",
        "--dump",
        dump.to_str().unwrap(),
        &inputs,
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let pairs = v["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 4);
    let (want, _) = fixture_int(
        "expected/tokenizer.safetensors",
        "calvin_2786_2850.pairs.indices",
    );
    let got: Vec<i64> = pairs
        .iter()
        .flat_map(|p| {
            p["ids"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_i64().unwrap())
        })
        .collect();
    assert_eq!(got, want);
    assert!(
        pairs[0]["from"].as_str().unwrap().ends_with("f000.png")
            && pairs[0]["to"].as_str().unwrap().ends_with("f005.png")
    );
    let d = moto::checkpoint::read_safetensors(&dump).unwrap();
    for k in [
        "pixels",
        "mae.last_hidden_state",
        "m_former.last_hidden_state",
        "m_former.queries",
        "vq_down",
        "vq.distances",
        "ids",
    ] {
        assert!(d.contains_key(k), "dump lacks {k}");
    }
    // Plain output, with a stride: frames 0, 10, 20 → two pairs.
    let (ok, out, _) = moto(&["tokenize", "--model", &model, "--stride", "2", &inputs]);
    assert!(ok);
    assert_eq!(out.lines().count(), 2);
    assert_eq!(out.lines().next().unwrap().split(' ').count(), 8);

    let png = tmp.path().join("next.png");
    let ids = want[..8]
        .iter()
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let (ok, _, err) = moto(&[
        "decode",
        "--model",
        &model,
        "--frame",
        &input("f000"),
        "--ids",
        &ids,
        "--out",
        png.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let got = moto::image::RgbImage::load(&png).unwrap();
    let want_png = moto::image::RgbImage::load(
        &fixtures().join("expected/png/calvin_2786_2850_recons_k0.png"),
    )
    .unwrap();
    assert!(got
        .data
        .iter()
        .zip(&want_png.data)
        .all(|(a, b)| (*a as i32 - *b as i32).abs() <= 1));

    let gif = tmp.path().join("imitate.gif");
    let frames = tmp.path().join("frames");
    let (ok, _, err) = moto(&[
        "imitate",
        "--model",
        &model,
        "--demo",
        &inputs,
        "--frame",
        &input("f005"),
        "--out",
        gif.to_str().unwrap(),
        "--frames-dir",
        frames.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    assert!(gif.exists());
    assert_eq!(std::fs::read_dir(&frames).unwrap().count(), 5);
}

fn assert_fails(args: &[&str], needle: &str, not_written: &Path) {
    let (ok, _, err) = moto(args);
    assert!(!ok, "{args:?} should fail");
    assert!(
        err.contains(needle),
        "stderr `{err}` should mention `{needle}`"
    );
    assert!(
        !not_written.exists(),
        "{} was written",
        not_written.display()
    );
}

#[test]
fn command_line_errors_exit_non_zero_and_write_nothing() {
    let model = converted("latent_motion_tokenizer").display().to_string();
    let gpt = converted("moto_gpt_pretrained").display().to_string();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.png");
    let o = out.to_str().unwrap();
    let f0 = input("f000");
    assert_fails(
        &[
            "decode",
            "--model",
            &model,
            "--frame",
            &f0,
            "--ids",
            "1,2,3,4,5,6,7,128",
            "--out",
            o,
        ],
        "out of the codebook range",
        &out,
    );
    assert_fails(
        &[
            "decode", "--model", &model, "--frame", &f0, "--ids", "1,2,3", "--out", o,
        ],
        "needs 8 ids",
        &out,
    );
    assert_fails(
        &[
            "decode",
            "--model",
            &gpt,
            "--frame",
            &f0,
            "--ids",
            "1,2,3,4,5,6,7,8",
            "--out",
            o,
        ],
        "not a latent motion tokenizer",
        &out,
    );
    let bad = tmp.path().join("bad.png");
    std::fs::write(&bad, b"not an image").unwrap();
    assert_fails(
        &[
            "decode",
            "--model",
            &model,
            "--frame",
            bad.to_str().unwrap(),
            "--ids",
            "1,2,3,4,5,6,7,8",
            "--out",
            o,
        ],
        "cannot read image",
        &out,
    );
    assert_fails(
        &["tokenize", "--model", &model, &f0],
        "at least two frames",
        &out,
    );
    // Frames of different sizes in one call.
    let small = tmp.path().join("small.png");
    moto::image::RgbImage {
        width: 20,
        height: 10,
        data: vec![9; 600],
    }
    .save_png(&small)
    .unwrap();
    assert_fails(
        &["tokenize", "--model", &model, &f0, small.to_str().unwrap()],
        "share a size",
        &out,
    );
    let gif = tmp.path().join("x.gif");
    assert_fails(
        &[
            "imitate",
            "--model",
            &model,
            "--demo",
            &f0,
            "--frame",
            &f0,
            "--out",
            gif.to_str().unwrap(),
        ],
        "at least two frames",
        &gif,
    );
    assert_fails(
        &[
            "tokenize",
            "--model",
            tmp.path().to_str().unwrap(),
            &f0,
            &f0,
        ],
        "not a converted moto model folder",
        &out,
    );
}

#[test]
fn generate_score_act_from_the_command_line() {
    let tok = converted("latent_motion_tokenizer").display().to_string();
    let gpt = converted("moto_gpt_pretrained").display().to_string();
    let calvin = converted("moto_gpt_finetuned_calvin").display().to_string();
    let tmp = tempfile::tempdir().unwrap();
    let gif = tmp.path().join("gen.gif");
    let instr = "pick up the red block";
    let (ok, out, err) = moto(&[
        "generate",
        "--gpt",
        &gpt,
        "--tokenizer",
        &tok,
        "--frame",
        &input("f000"),
        "--instruction",
        instr,
        "--frames",
        "4",
        "--out",
        gif.to_str().unwrap(),
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let (want, _) = fixture_int(
        "expected/generation.safetensors",
        "greedy.latent_motion_ids",
    );
    let got: Vec<i64> = v["ids"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().iter().map(|x| x.as_i64().unwrap()))
        .collect();
    assert_eq!(got, want);
    assert!(v["timing_ms"]["generate"].as_f64().is_some() && gif.exists());

    let inputs = fixtures().join("inputs").display().to_string();
    let (ok, out, err) = moto(&[
        "score",
        "--gpt",
        &gpt,
        "--tokenizer",
        &tok,
        "--instruction",
        instr,
        "--json",
        &inputs,
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["ids"].as_array().unwrap().len(), 4);
    assert_eq!(v["per_token"][0].as_array().unwrap().len(), 8);
    let total: f64 = v["per_step"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .sum();
    assert!((total - v["total"].as_f64().unwrap()).abs() < 1e-3);

    let dump = tmp.path().join("act.safetensors");
    let (ok, out, err) = moto(&[
        "act",
        "--model",
        &calvin,
        "--frame",
        &input("f000"),
        "--instruction",
        instr,
        "--chunk",
        "8",
        "--binary-gripper",
        "--json",
        "--dump",
        dump.to_str().unwrap(),
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let got: Vec<f32> = v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect();
    assert_close(
        "act --json",
        &got,
        &fixture_f32(
            "expected/moto_gpt_finetuned_calvin.safetensors",
            "mlmp1.step_action",
        )
        .0,
        1e-4,
    );
    let d = moto::checkpoint::read_safetensors(&dump).unwrap();
    for k in [
        "t5.last_hidden_state",
        "stacked_inputs",
        "attention_mask",
        "gpt.last_hidden_state",
        "latent_logits",
        "actions",
    ] {
        assert!(d.contains_key(k), "act dump lacks {k}");
    }
    // MLMP 0: latents decoded first, by the official full recomputation here.
    let (ok, out, err) = moto(&[
        "act",
        "--model",
        &calvin,
        "--frame",
        &input("f000"),
        "--instruction",
        instr,
        "--chunk",
        "8",
        "--binary-gripper",
        "--mlmp",
        "0",
        "--no-kv-cache",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let got: Vec<f32> = v["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap() as f32)
        })
        .collect();
    assert_close(
        "act --mlmp 0 --no-kv-cache",
        &got,
        &fixture_f32(
            "expected/moto_gpt_finetuned_calvin.safetensors",
            "mlmp0.step_action",
        )
        .0,
        1e-4,
    );
    let (ok, _, err) = moto(&[
        "act",
        "--model",
        &gpt,
        "--frame",
        &input("f000"),
        "--instruction",
        instr,
    ]);
    assert!(!ok && err.contains("pre-trained"), "{err}");
    let (ok, _, err) = moto(&[
        "act",
        "--model",
        &calvin,
        "--frame",
        &input("f000"),
        "--instruction",
        "",
    ]);
    assert!(!ok && err.contains("empty"), "{err}");
}

/// `act --episode`: the evaluation loop over frames, against the official wrapper's outputs.
#[test]
fn act_runs_an_episode_as_the_evaluation_loop_does() {
    let calvin = converted("moto_gpt_finetuned_calvin").display().to_string();
    let instr = "pick up the red block";
    let ex = "expected/moto_gpt_finetuned_calvin.safetensors";
    let actions = |v: &serde_json::Value| -> Vec<Vec<f32>> {
        v["steps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| {
                s["action"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|x| x.as_f64().unwrap() as f32)
                    .collect()
            })
            .collect()
    };
    // With the temporal ensemble every frame calls: the three calls of the fixture.
    let (f0, f5, f10) = (input("f000"), input("f005"), input("f010"));
    let (ok, out, err) = moto(&[
        "act",
        "--model",
        &calvin,
        "--episode",
        &f0,
        &f5,
        &f10,
        "--instruction",
        instr,
        "--chunk",
        "8",
        "--binary-gripper",
        "--temporal-ensemble",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["calls"], 3);
    let want: Vec<f32> = {
        let bytes = std::fs::read(fixtures().join(ex)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        bytemuck::pod_collect_to_vec::<u8, f64>(
            st.tensor("temporal_ensemble.actions").unwrap().data(),
        )
        .iter()
        .map(|&x| x as f32)
        .collect()
    };
    assert_close(
        "act --episode --temporal-ensemble",
        &actions(&v).concat(),
        &want,
        1e-4,
    );
    // Without it a call's chunk serves the frames after it: 5 frames at 2 actions per call
    // call at frames 0, 2 and 4, and the first call's chunk is the fixture's first 2 actions.
    let inputs = fixtures().join("inputs").display().to_string();
    let (ok, out, err) = moto(&[
        "act",
        "--model",
        &calvin,
        "--episode",
        &inputs,
        "--instruction",
        instr,
        "--chunk",
        "2",
        "--binary-gripper",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let calls: Vec<bool> = v["steps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["call"].as_bool().unwrap())
        .collect();
    assert_eq!(calls, [true, false, true, false, true]);
    assert!(v["steps"][4]["frame"]
        .as_str()
        .unwrap()
        .ends_with("f020.png"));
    let step = fixture_f32(ex, "mlmp1.step_action").0;
    assert_close(
        "act --episode, first chunk",
        &actions(&v)[..2].concat(),
        &step[..14],
        1e-4,
    );
    // Unreadable frames fail before anything runs; --frame and --episode exclude each other.
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.png");
    std::fs::write(&bad, b"not a png").unwrap();
    let (ok, out, err) = moto(&[
        "act",
        "--model",
        &calvin,
        "--episode",
        &f0,
        bad.to_str().unwrap(),
        "--instruction",
        instr,
    ]);
    assert!(!ok && err.contains("bad.png") && out.is_empty(), "{err}");
    let (ok, _, err) = moto(&[
        "act",
        "--model",
        &calvin,
        "--frame",
        &f0,
        "--episode",
        &f5,
        "--instruction",
        instr,
    ]);
    assert!(!ok && err.contains("cannot be used with"), "{err}");
}

#[test]
fn demo_runs_every_stage_on_the_shipped_models() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let (ok, stdout, err) = moto(&["demo", "--out", out.to_str().unwrap(), "--frames", "5"]);
    assert!(ok, "{err}");
    assert!(stdout.contains("wrote"), "{stdout}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["tokenizer_ids"].as_array().unwrap().len(), 4);
    assert_eq!(summary["generated_ids"].as_array().unwrap().len(), 4);
    assert!(summary["policy"]["note"]
        .as_str()
        .unwrap()
        .contains("random weights"));
    // The trained demo GPT finds the real order of the clip more plausible than a shuffled one.
    assert!(
        summary["score"]["real_total"].as_f64().unwrap()
            > summary["score"]["shuffled_total"].as_f64().unwrap()
    );
    // The shipped tokenizer is trained: its reconstructions beat copying the previous frame.
    let mse = &summary["reconstruction_mse"];
    assert!(
        mse["decoded"].as_f64().unwrap() < 0.8 * mse["copy_previous_frame"].as_f64().unwrap(),
        "{mse}"
    );
    for k in ["strip", "gif"] {
        assert!(std::path::Path::new(summary["outputs"][k].as_str().unwrap()).exists());
    }
    let strip = moto::image::RgbImage::load(std::path::Path::new(
        summary["outputs"]["strip"].as_str().unwrap(),
    ))
    .unwrap();
    assert_eq!((strip.width, strip.height), (5 * 192, 3 * 192));
}

fn videos() -> Vec<std::path::PathBuf> {
    let mut v: Vec<_> = std::fs::read_dir(fixtures().join("videos"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "mp4"))
        .collect();
    v.sort();
    assert_eq!(v.len(), 2);
    v
}

fn ffmpeg(args: &[&str]) {
    let out = Command::new("ffmpeg")
        .args(["-v", "error", "-nostdin", "-y"])
        .args(args)
        .output()
        .expect("the video tests need ffmpeg (.ci/run installs it)");
    assert!(
        out.status.success(),
        "ffmpeg {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn tokenize_json(model: &str, input: &Path, stride: &str) -> serde_json::Value {
    let (ok, out, err) = moto(&[
        "tokenize",
        "--model",
        model,
        "--json",
        "--quiet",
        "--stride",
        stride,
        input.to_str().unwrap(),
    ]);
    assert!(ok, "{}: {err}", input.display());
    serde_json::from_str(&out).unwrap()
}

/// A video tokenizes exactly as its frames decoded to PNG by the same ffmpeg, the pairs named by
/// frame index; a truncated, damaged or unreadable one is an error, never a shorter result.
#[test]
fn videos_tokenize_as_their_frames_and_damaged_videos_fail() {
    let model = converted("latent_motion_tokenizer").display().to_string();
    let tmp = tempfile::tempdir().unwrap();
    for video in videos() {
        let frames = tmp.path().join(video.file_stem().unwrap());
        std::fs::create_dir(&frames).unwrap();
        ffmpeg(&[
            "-i",
            video.to_str().unwrap(),
            frames.join("%06d.png").to_str().unwrap(),
        ]);
        let n = std::fs::read_dir(&frames).unwrap().count();
        let (from_video, from_png) = (
            tokenize_json(&model, &video, "5"),
            tokenize_json(&model, &frames, "5"),
        );
        let ids = |v: &serde_json::Value| {
            v["pairs"]
                .as_array()
                .unwrap()
                .iter()
                .map(|p| p["ids"].clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(ids(&from_video), ids(&from_png), "{}", video.display());
        assert_eq!(ids(&from_video).len(), n.div_ceil(5) - 1);
        let pair = &from_video["pairs"][1];
        assert_eq!(
            pair["from"].as_str().unwrap(),
            format!("{}#5", video.display())
        );
        assert_eq!(
            pair["to"].as_str().unwrap(),
            format!("{}#10", video.display())
        );
    }
    let video = &videos()[0];
    let bytes = std::fs::read(video).unwrap();
    // The sample as it is, and with its index moved to the front (so that a cut file still
    // starts to decode, and ffmpeg may exit 0 on what it could read).
    let faststart = tmp.path().join("faststart.mp4");
    ffmpeg(&[
        "-i",
        video.to_str().unwrap(),
        "-c",
        "copy",
        "-movflags",
        "+faststart",
        faststart.to_str().unwrap(),
    ]);
    let cases = [
        ("cut.mp4", bytes[..bytes.len() / 2].to_vec()),
        ("cut-faststart.mp4", {
            let b = std::fs::read(&faststart).unwrap();
            b[..b.len() * 2 / 3].to_vec()
        }),
        ("garbage.mp4", b"not really a video".to_vec()),
    ];
    for (name, data) in cases {
        let p = tmp.path().join(name);
        std::fs::write(&p, data).unwrap();
        let (code, err) = exit_code(&["tokenize", "--model", &model, p.to_str().unwrap()]);
        assert_eq!(code, Some(1), "{name}: {err}");
        assert!(
            err.contains(name)
                && (err.contains("truncated or corrupt")
                    || err.contains("could not decode")
                    || err.contains("cannot read this video")),
            "{name}: {err}"
        );
    }
    // Without ffmpeg on PATH the error says what is missing.
    let out = Command::new(env!("CARGO_BIN_EXE_moto"))
        .args(["tokenize", "--model", &model, video.to_str().unwrap()])
        .env("PATH", "")
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .output()
        .unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("ffmpeg"));
}

/// Output piped into a reader that closes early (`moto info | head -1`) ends the process
/// quietly, as other Unix tools end, not in a panic on the closed stdout.
#[cfg(unix)]
#[test]
fn a_reader_that_stops_early_ends_the_output_without_a_panic() {
    use std::io::BufRead;
    use std::os::unix::process::ExitStatusExt;
    let mut child = Command::new(env!("CARGO_BIN_EXE_moto"))
        .arg("info")
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut first = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut first)
        .unwrap();
    // The reader is gone; what `info` prints after its first line meets a closed pipe.
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(
        out.status.success() || out.status.signal() == Some(libc::SIGPIPE),
        "{:?}: {err}",
        out.status
    );
    assert!(!first.is_empty());
}

/// lavapipe at `LP_NATIVE_VECTOR_WIDTH=1024` (Mesa 22.3) reports 32-lane subgroups and runs
/// subgroups of 16, so kernels generated for 32 lanes leave outputs unwritten. The check at
/// device open turns subgroups off where a dispatch sees another size than the driver reports,
/// and the tokenizer's ids stay those of the fixtures whatever the driver does.
#[test]
fn a_driver_that_misreports_its_subgroup_size_still_gives_the_fixture_ids() {
    let run = |args: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_moto"))
            .args(args)
            .env("XDG_RUNTIME_DIR", std::env::temp_dir())
            .env("LP_NATIVE_VECTOR_WIDTH", "1024")
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (ok, info, err) = run(&["info"]);
    assert!(ok, "{err}");
    if !info.contains("llvmpipe (LLVM") || !info.contains("1024 bits") {
        eprintln!("skipped: the adapter in use is not lavapipe at 1024 bits");
        return;
    }
    let line = info
        .lines()
        .find(|l| l.trim_start().starts_with("SUBGROUP"))
        .unwrap_or_default()
        .to_string();
    eprintln!("{line}");
    let model = converted("latent_motion_tokenizer").display().to_string();
    let inputs = fixtures().join("inputs").display().to_string();
    let (ok, out, err) = run(&["tokenize", "--model", &model, "--json", &inputs]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let got: Vec<i64> = v["pairs"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|p| {
            p["ids"]
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_i64().unwrap())
        })
        .collect();
    let (want, _) = fixture_int(
        "expected/tokenizer.safetensors",
        "calvin_2786_2850.pairs.indices",
    );
    assert_eq!(got, want, "{line}");
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// A PNG file of a few bytes whose header claims `w` x `h` pixels.
fn png_claiming(path: &Path, w: u32, h: u32) {
    let chunk = |t: &[u8], d: &[u8]| {
        [
            &(d.len() as u32).to_be_bytes()[..],
            t,
            d,
            &crc32(&[t, d].concat()).to_be_bytes(),
        ]
        .concat()
    };
    let ihdr = [&w.to_be_bytes()[..], &h.to_be_bytes(), &[8, 2, 0, 0, 0]].concat();
    let png = [
        &b"\x89PNG\r\n\x1a\n"[..],
        &chunk(b"IHDR", &ihdr),
        &chunk(b"IDAT", &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01]),
        &chunk(b"IEND", &[]),
    ]
    .concat();
    std::fs::write(path, png).unwrap();
}

fn exit_code(args: &[&str]) -> (Option<i32>, String) {
    let out = run(args);
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

/// Careless or hostile inputs: each a clear error and exit 1 (no panic's 101, no abort's 134),
/// before anything large is allocated.
#[test]
fn oversized_and_edited_inputs_are_refused_with_exit_1() {
    let model = converted("latent_motion_tokenizer").display().to_string();
    let gpt = converted("moto_gpt_pretrained").display().to_string();
    let tmp = tempfile::tempdir().unwrap();
    let f0 = input("f000");
    let big = tmp.path().join("big.png");
    png_claiming(&big, 12000, 12000);
    let t = std::time::Instant::now();
    let (code, err) = exit_code(&["tokenize", "--model", &model, big.to_str().unwrap(), &f0]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("12000x12000") && err.contains(&moto::image::MAX_IMAGE_SIDE.to_string()),
        "{err}"
    );
    assert!(t.elapsed().as_secs() < 60);
    let out = tmp.path().join("gen.gif");
    let (code, err) = exit_code(&[
        "generate",
        "--gpt",
        &gpt,
        "--tokenizer",
        &model,
        "--frame",
        &f0,
        "--instruction",
        INSTR,
        "--frames",
        "100000",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains(&format!("1..={}", moto::pipelines::generate::MAX_FRAMES)),
        "{err}"
    );
    // An output the writer cannot make is reported by the user's name for it.
    let txt = tmp.path().join("next.txt");
    let (code, err) = exit_code(&[
        "decode",
        "--model",
        &model,
        "--frame",
        &f0,
        "--ids",
        "1,2,3,4,5,6,7,8",
        "--out",
        txt.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains(&txt.display().to_string()) && !err.contains(".partial-"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_dir(tmp.path()).unwrap().count(),
        1,
        "something was left behind"
    );
    // An edited config.json: a division by zero and a 120 GB allocation before; errors now.
    let edited = tmp.path().join("edited");
    std::fs::create_dir(&edited).unwrap();
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(Path::new(&model).join(f), edited.join(f)).unwrap();
    }
    let good: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(edited.join("config.json")).unwrap())
            .unwrap();
    for (path, value) in [
        (&["model", "mae", "vit", "heads"][..], 0),
        (&["model", "mae", "patch_size"][..], 0),
        (&["model", "preprocess", "size"][..], 100000),
    ] {
        let mut v = good.clone();
        *path.iter().fold(&mut v, |v, k| &mut v[*k]) = value.into();
        std::fs::write(edited.join("config.json"), v.to_string()).unwrap();
        let (code, err) = exit_code(&["tokenize", "--model", edited.to_str().unwrap(), &f0, &f0]);
        assert_eq!(code, Some(1), "{path:?} = {value}: {err}");
        assert!(
            err.contains("config.json") && err.contains(path.last().unwrap()),
            "{path:?}: {err}"
        );
    }
}

/// The server's options are checked before the model loads: a folder that does not exist is
/// not even looked at.
#[test]
fn serve_checks_its_options_before_loading_the_model() {
    let nowhere = "/nonexistent/model";
    for (args, needle) in [
        (&["--max-message-bytes", "0"][..], "--max-message-bytes"),
        (&["--host", "no such host.invalid"][..], "--host"),
        (&["--max-connections", "0"][..], "--max-connections"),
        (&["--handshake-timeout", "0"][..], "--handshake-timeout"),
        (&["--message-timeout", "1e9"][..], "--message-timeout"),
    ] {
        let (code, err) =
            exit_code(&[&["serve", "--model", nowhere, "--port", "0"][..], args].concat());
        assert_eq!(code, Some(1), "{args:?}: {err}");
        assert!(
            err.contains(needle) && !err.contains(nowhere),
            "{args:?}: {err}"
        );
    }
}

/// `moto kernels --dump` writes every source the engine generates, as it builds it, and a
/// WebGPU compiler's copy with the `enable` directives naga does without.
#[test]
fn kernels_dump_writes_every_generated_source() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("kernels");
    let (ok, out, err) = moto(&["kernels", "--dump", dir.to_str().unwrap()]);
    assert!(ok, "{err}");
    let sources = moto::ops::all_shader_sources().unwrap();
    let read = |dir: &Path| -> Vec<serde_json::Value> {
        serde_json::from_slice::<serde_json::Value>(
            &std::fs::read(dir.join("manifest.json")).unwrap(),
        )
        .unwrap()
        .as_array()
        .unwrap()
        .clone()
    };
    let entries = read(&dir);
    assert!(out.contains(&format!("{} kernels", entries.len())), "{out}");
    // The listed sources first, then the matmul kernels the plans add for both kinds of device.
    assert!(entries.len() > sources.len(), "{} entries", entries.len());
    for (e, (name, src)) in entries.iter().zip(&sources) {
        assert_eq!(e["name"], *name);
        let file = std::fs::read_to_string(dir.join(e["file"].as_str().unwrap())).unwrap();
        assert_eq!(&file, src, "{name}");
        let web = std::fs::read_to_string(dir.join(e["webgpu_file"].as_str().unwrap())).unwrap();
        if src.contains("subgroupBroadcast") || src.contains("subgroupAdd") {
            let head: Vec<&str> = web
                .lines()
                .take_while(|l| l.starts_with("enable "))
                .collect();
            assert!(head.contains(&"enable subgroups;"), "{name}: {head:?}");
        }
        assert!(!e["entries"].as_array().unwrap().is_empty(), "{name}");
        assert_eq!(
            e["exempt"].is_null(),
            !src.lines()
                .any(|l| l.trim() == "enable wgpu_cooperative_matrix;"),
            "{name}"
        );
    }
    let planned = |entries: &[serde_json::Value], label: &str| {
        entries
            .iter()
            .filter(|e| e["name"].as_str().unwrap().contains(label))
            .count()
    };
    assert!(planned(&entries, "(gpu, 32 lanes)") > 0 && planned(&entries, "(cpu, 8 lanes)") > 0);
    // --for gpu: the GPU plans' kernels only, among them 32-lane subgroup ones.
    let gpu_dir = tmp.path().join("gpu");
    let (ok, _, err) = moto(&[
        "kernels",
        "--dump",
        gpu_dir.to_str().unwrap(),
        "--for",
        "gpu",
    ]);
    assert!(ok, "{err}");
    let gpu = read(&gpu_dir);
    assert!(planned(&gpu, "(gpu, 32 lanes)") > 0 && planned(&gpu, "(cpu,") == 0);
    // Into a path that is a file: an error, nothing written.
    let file = tmp.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let (ok, _, err) = moto(&["kernels", "--dump", file.to_str().unwrap()]);
    assert!(!ok && err.contains("a-file"), "{err}");
}
