//! `moto demo`: every stage on a real sample clip with the shipped demo models: tokenize,
//! reconstruct, generate from the first frame and instruction, score the real trajectory
//! against a shuffled one, and one policy step. Writes strips (PNG), a GIF and a JSON summary.

use moto::error::{Error, Result};
use moto::image::{hstack, save_gif, to_rgb8, vstack, RgbImage};
use moto::models::moto_gpt::MotoGpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::pipelines::generate::{self, Decoding};
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::pipelines::score;
use moto::Gpu;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// 2× nearest-neighbour upscaling, so the small demo frames are visible.
fn upscale(img: &RgbImage, f: usize) -> RgbImage {
    let (w, h) = (img.width * f, img.height * f);
    let mut data = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let s = ((y / f) * img.width + x / f) * 3;
            data[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&img.data[s..s + 3]);
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

fn ms(t: Instant) -> f64 {
    (t.elapsed().as_secs_f64() * 1e4).round() / 10.0
}

pub struct DemoArgs<'a> {
    pub out: &'a Path,
    pub model_dir: Option<&'a Path>,
    pub clip: Option<&'a str>,
    pub frames: usize,
}

pub fn demo(gpu: &Arc<Gpu>, a: &DemoArgs) -> Result<()> {
    let root = super::options::weights_dir();
    let models = a
        .model_dir
        .map(Path::to_path_buf)
        .unwrap_or_else(|| root.join("demo"));
    let samples = root.join("samples");
    let instr_path = samples.join("instructions.json");
    let text = std::fs::read_to_string(&instr_path).map_err(|e| Error::Io {
        path: instr_path.clone(),
        source: e,
    })?;
    let instructions: BTreeMap<String, String> =
        serde_json::from_str(&text).map_err(|e| Error::file(&instr_path, e.to_string()))?;
    let clip = a
        .clip
        .map(str::to_string)
        .or_else(|| instructions.keys().find(|k| k.contains("2786")).cloned())
        .or_else(|| instructions.keys().next().cloned())
        .ok_or_else(|| Error::file(&instr_path, "no clips"))?;
    let instruction = instructions.get(&clip).ok_or_else(|| {
        Error::input(format!(
            "unknown clip `{clip}`; available: {}",
            instructions.keys().cloned().collect::<Vec<_>>().join(", ")
        ))
    })?;
    let mut paths: Vec<PathBuf> = std::fs::read_dir(samples.join(&clip))
        .map_err(|e| Error::Io {
            path: samples.join(&clip),
            source: e,
        })?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    paths.sort();
    // Three frames at least: the shuffle below keeps the first and reverses the rest.
    paths.truncate(a.frames.max(3));
    if paths.len() < 3 {
        return Err(Error::input(format!(
            "clip `{clip}` has {} frames; the demo needs 3",
            paths.len()
        )));
    }
    std::fs::create_dir_all(a.out).map_err(|e| Error::Io {
        path: a.out.into(),
        source: e,
    })?;
    let mut timing = serde_json::Map::new();

    let t = Instant::now();
    let tok = LatentMotionTokenizer::load(gpu, &models.join("latent_motion_tokenizer"))?;
    let gpt = MotoGpt::load(gpu, &models.join("moto_gpt_pretrained"))?;
    timing.insert("load".into(), ms(t).into());
    let pre = &tok.cfg.preprocess;
    let real: Vec<RgbImage> = moto::image::read_inputs(&paths, 1)?
        .into_iter()
        .map(|f| f.image)
        .collect();
    let frames: Vec<Vec<f32>> = real
        .iter()
        .map(|f| f.preprocess(pre))
        .collect::<Result<_>>()?;
    println!(
        "clip {clip}: {} frames, instruction \"{instruction}\"",
        frames.len()
    );

    let t = Instant::now();
    let ids = tok.tokenize(&frames)?;
    timing.insert("tokenize".into(), ms(t).into());
    let t = Instant::now();
    let recon = tok.decode(&frames[..frames.len() - 1], &ids)?;
    timing.insert("reconstruct".into(), ms(t).into());
    // Mean squared error per value in normalised pixel space, as the demo models' README
    // reports it: the reconstructions against the next real frame, and the previous frame
    // against it (what a decoder ignoring the motion tokens could at best approach).
    let mse = |a: &[Vec<f32>], b: &[Vec<f32>]| {
        let (sum, n) = a
            .iter()
            .zip(b)
            .flat_map(|(x, y)| x.iter().zip(y))
            .fold((0f64, 0usize), |(s, n), (x, y)| {
                (s + ((x - y) as f64).powi(2), n + 1)
            });
        sum / n.max(1) as f64
    };
    let recon_mse = mse(&recon, &frames[1..]);
    let copy_mse = mse(&frames[..frames.len() - 1], &frames[1..]);
    let t = Instant::now();
    let gen = generate::generate(
        &gpt,
        &tok,
        &frames[0],
        instruction,
        frames.len() - 1,
        &Decoding::Greedy,
        true,
        |_| {},
    )?;
    timing.insert("generate".into(), ms(t).into());

    // Trajectory rationality: the real order against a shuffled one (a fixed permutation).
    let t = Instant::now();
    let real_score = score::score_frames(&gpt, &tok, &frames, instruction)?;
    let mut order: Vec<usize> = (0..frames.len()).collect();
    order[1..].reverse();
    let shuffled: Vec<Vec<f32>> = order.iter().map(|&i| frames[i].clone()).collect();
    let shuffled_score = score::score_frames(&gpt, &tok, &shuffled, instruction)?;
    timing.insert("score".into(), ms(t).into());

    // A policy step (the shipped fine-tuned model has random weights: no trained action demo exists).
    let policy_dir = models.join("moto_gpt_finetuned");
    let policy_dir = if policy_dir.exists() {
        policy_dir
    } else {
        root.join("demo/moto_gpt_finetuned_random")
    };
    let mut pol = Policy::load(gpu, &policy_dir, PolicyOptions::default())?;
    let pframe = real[0].preprocess(&pol.gpt.cfg.preprocess)?;
    let t = Instant::now();
    let act = pol.step(&pframe, instruction)?;
    timing.insert("policy_step_first_call".into(), ms(t).into());
    let t = Instant::now();
    let act = pol.step(&pframe, instruction).map(|s| {
        if s.actions == act.actions {
            s
        } else {
            act.clone()
        }
    })?;
    timing.insert("policy_step".into(), ms(t).into());

    // Strips: real / reconstructed / generated, frame 0 first in every row.
    let vis = |x: &[f32]| to_rgb8(x, pre).map(|i| upscale(&i, 2));
    let row_real: Vec<RgbImage> = frames.iter().map(|f| vis(f)).collect::<Result<_>>()?;
    let mut row_recon = vec![row_real[0].clone()];
    row_recon.extend(recon.iter().map(|f| vis(f)).collect::<Result<Vec<_>>>()?);
    let mut row_gen = vec![row_real[0].clone()];
    row_gen.extend(
        gen.iter()
            .map(|g| vis(&g.frame))
            .collect::<Result<Vec<_>>>()?,
    );
    let strip = vstack(&[hstack(&row_real)?, hstack(&row_recon)?, hstack(&row_gen)?])?;
    let strip_path = a.out.join(format!("{clip}_real_recon_gen.png"));
    strip.save_png(&strip_path)?;
    let gif_frames: Vec<RgbImage> = (0..row_real.len())
        .map(|k| {
            hstack(&[
                row_real[k].clone(),
                row_recon[k].clone(),
                row_gen[k].clone(),
            ])
        })
        .collect::<Result<_>>()?;
    let gif_path = a.out.join(format!("{clip}_real_recon_gen.gif"));
    save_gif(&gif_path, &gif_frames, 300)?;

    let summary = serde_json::json!({
        "clip": clip,
        "instruction": instruction,
        "adapter": gpu.adapter_name(),
        "frames": paths.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "tokenizer_ids": ids,
        "reconstruction_mse": {"decoded": recon_mse, "copy_previous_frame": copy_mse},
        "generated_ids": gen.iter().map(|g| g.ids.clone()).collect::<Vec<_>>(),
        "score": {"real_total": real_score.total, "shuffled_total": shuffled_score.total, "real_per_step": real_score.per_step, "shuffled_per_step": shuffled_score.per_step},
        "policy": {"model": policy_dir.display().to_string(), "note": "actions from a fine-tuned model with random weights (no trained action model is shipped)", "actions": act.actions},
        "timing_ms": timing,
        "outputs": {"strip": strip_path.display().to_string(), "gif": gif_path.display().to_string()},
    });
    let json_path = a.out.join("summary.json");
    std::fs::write(
        &json_path,
        serde_json::to_string_pretty(&summary).unwrap_or_default(),
    )
    .map_err(|e| Error::Io {
        path: json_path.clone(),
        source: e,
    })?;
    println!(
        "tokenized {} pairs, reconstructed them (MSE {recon_mse:.4}; copying the previous frame {copy_mse:.4}), generated {} frames",
        ids.len(),
        gen.len()
    );
    println!(
        "log-likelihood of the real trajectory {:.2} vs shuffled {:.2} (higher = more plausible)",
        real_score.total, shuffled_score.total
    );
    println!(
        "policy step: {} actions of {} (random-weight action model, for plumbing only)",
        act.actions.len(),
        pol.gpt.cfg.act_dim
    );
    println!(
        "wrote {}\n      {}\n      {}",
        strip_path.display(),
        gif_path.display(),
        json_path.display()
    );
    Ok(())
}
