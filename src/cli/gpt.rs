//! `moto generate`, `moto score`, `moto act`.

use super::{progress, write_atomic, Dump};
use moto::error::{Error, Result};
use moto::image::{read_inputs, save_gif, to_rgb8, RgbImage};
use moto::models::moto_gpt::MotoGpt;
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::pipelines::generate::{self, Decoding};
use moto::pipelines::policy::{Policy, PolicyOptions};
use moto::pipelines::score;
use moto::Gpu;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

fn ms(t: Instant) -> f64 {
    (t.elapsed().as_secs_f64() * 1e4).round() / 10.0
}

/// Tensors of one teacher-forced pass, for `--dump`.
fn dump_forward(
    m: &MotoGpt,
    frame: &[f32],
    instruction: &str,
    ids: &[u32],
    mlmp_keep: bool,
    path: &Path,
) -> Result<()> {
    let p = m.prepare(frame, instruction, mlmp_keep)?;
    let out = generate::full_forward(m, &p, ids, true)?;
    let (n, h, c) = (p.layout.n, m.cfg.hidden_size, m.cfg.codebook_size);
    let (t, nl) = (m.cfg.sequence_length, m.cfg.per_latent_motion_len);
    let mut d = Dump::default();
    let t5 = m.t5_output(instruction)?;
    d.f32(
        "t5.last_hidden_state",
        &[1, p.lang_ids.len(), m.cfg.t5.d_model],
        &t5,
    );
    d.i64(
        "language",
        &[1, p.lang_ids.len()],
        p.lang_ids.iter().map(|&v| v as i64),
    );
    d.f32("stacked_inputs", &[1, n, h], &out.stacked);
    d.i64(
        "attention_mask",
        &[1, 1, n, n],
        out.mask.iter().map(|&v| v as i64),
    );
    d.f32("gpt.last_hidden_state", &[1, n, h], &out.hidden);
    d.f32("latent_logits", &[1, t, nl, c], &out.latent_logits);
    if !out.arm.is_empty() {
        let chunk = m.cfg.chunk_size;
        d.f32(
            "arm_action_preds",
            &[1, t, chunk, m.cfg.act_dim - 1],
            &out.arm,
        );
        d.f32("gripper_action_preds", &[1, t, chunk, 1], &out.gripper);
    }
    d.write(path)
}

pub struct GenerateArgs<'a> {
    pub gpt: &'a Path,
    pub tokenizer: &'a Path,
    pub frame: &'a Path,
    pub instruction: &'a str,
    pub frames: usize,
    pub decoding: Decoding,
    pub kv_cache: bool,
    pub out: &'a Path,
    pub json: bool,
    pub dump: Option<&'a Path>,
    pub quiet: bool,
}

pub fn generate(gpu: &Arc<Gpu>, a: &GenerateArgs) -> Result<()> {
    if !(1..=moto::pipelines::generate::MAX_FRAMES).contains(&a.frames) {
        return Err(Error::input(format!(
            "--frames must be in 1..={}, got {}",
            moto::pipelines::generate::MAX_FRAMES,
            a.frames
        )));
    }
    let t0 = Instant::now();
    let gpt = MotoGpt::load(gpu, a.gpt)?;
    let tok = LatentMotionTokenizer::load(gpu, a.tokenizer)?;
    tok.warm_up()?;
    let load_ms = ms(t0);
    let first = RgbImage::load(a.frame)?.preprocess(&gpt.cfg.preprocess)?;
    let t1 = Instant::now();
    let pb = progress(a.frames, a.quiet, "generating");
    let out = generate::generate(
        &gpt,
        &tok,
        &first,
        a.instruction,
        a.frames,
        &a.decoding,
        a.kv_cache,
        |k| {
            if let Some(pb) = &pb {
                pb.set_position(k as u64);
            }
        },
    )?;
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    let gen_ms = ms(t1);
    let mut gif = vec![to_rgb8(&first, &gpt.cfg.preprocess)?];
    for g in &out {
        gif.push(to_rgb8(&g.frame, &gpt.cfg.preprocess)?);
    }
    if let Some(p) = a.dump {
        dump_forward(
            &gpt,
            &first,
            a.instruction,
            &vec![0; gpt.cfg.sequence_length * gpt.cfg.per_latent_motion_len],
            false,
            p,
        )?;
    }
    write_atomic(a.out, |tmp| save_gif(tmp, &gif, 250))?;
    let ids: Vec<&Vec<u8>> = out.iter().map(|g| &g.ids).collect();
    if a.json {
        println!(
            "{}",
            serde_json::json!({"ids": ids, "timing_ms": {"load": load_ms, "generate": gen_ms, "per_frame": gen_ms / a.frames as f64}})
        );
    } else {
        for i in &ids {
            println!(
                "{}",
                i.iter().map(u8::to_string).collect::<Vec<_>>().join(" ")
            );
        }
        eprintln!(
            "wrote {} ({} frames, {gen_ms} ms)",
            a.out.display(),
            gif.len()
        );
    }
    Ok(())
}

pub fn score(
    gpu: &Arc<Gpu>,
    gpt: &Path,
    tokenizer: &Path,
    instruction: &str,
    inputs: &[PathBuf],
    json: bool,
) -> Result<()> {
    let read = read_inputs(inputs, 1)?;
    if read.len() < 2 {
        return Err(Error::input(format!(
            "scoring needs at least two frames, got {}",
            read.len()
        )));
    }
    let gpt = MotoGpt::load(gpu, gpt)?;
    let tok = LatentMotionTokenizer::load(gpu, tokenizer)?;
    let frames: Vec<Vec<f32>> = read
        .iter()
        .map(|f| f.image.preprocess(&gpt.cfg.preprocess))
        .collect::<Result<_>>()?;
    let s = score::score_frames(&gpt, &tok, &frames, instruction)?;
    if json {
        println!(
            "{}",
            serde_json::json!({"ids": s.ids, "per_token": s.per_token, "per_step": s.per_step, "total": s.total})
        );
    } else {
        for (k, (ids, ll)) in s.ids.iter().zip(&s.per_step).enumerate() {
            println!("pair {k}: ids {:?} log-likelihood {ll:.4}", ids);
        }
        println!("total log-likelihood {:.4}", s.total);
    }
    Ok(())
}

/// What `act` runs the policy on.
pub enum Observations<'a> {
    /// One observation: one policy call.
    Frame(&'a Path),
    /// An episode's observations in order (image files, folders, videos).
    Episode(&'a [PathBuf]),
}

pub struct ActArgs<'a> {
    pub model: &'a Path,
    pub obs: Observations<'a>,
    pub instruction: &'a str,
    pub opts: PolicyOptions,
    pub json: bool,
    pub dump: Option<&'a Path>,
}

fn action_line(a: &[f32]) -> String {
    a.iter()
        .map(|v| format!("{v:+.5}"))
        .collect::<Vec<_>>()
        .join(" ")
}

pub fn act(gpu: &Arc<Gpu>, a: &ActArgs) -> Result<()> {
    // Frames are read and checked before the model loads: a bad one fails at once.
    let (names, frames): (Vec<String>, Vec<RgbImage>) = match a.obs {
        Observations::Frame(f) => (vec![f.display().to_string()], vec![RgbImage::load(f)?]),
        Observations::Episode(inputs) => {
            let read = read_inputs(inputs, 1)?;
            if read.is_empty() {
                return Err(Error::input("the episode has no frames"));
            }
            read.into_iter().map(|f| (f.name, f.image)).unzip()
        }
    };
    let t0 = Instant::now();
    let mut pol = Policy::load(gpu, a.model, a.opts.clone())?;
    let load_ms = ms(t0);
    let tw = Instant::now();
    pol.warm_up_for(&[a.instruction])?;
    let warm_ms = ms(tw);
    let frames: Vec<Vec<f32>> = frames
        .iter()
        .map(|f| f.preprocess(&pol.gpt.cfg.preprocess))
        .collect::<Result<_>>()?;
    match a.obs {
        Observations::Frame(_) => step_once(&mut pol, &frames[0], a, load_ms, warm_ms),
        Observations::Episode(_) => run_episode(&mut pol, &names, &frames, a, load_ms, warm_ms),
    }
}

/// One policy call, timed twice from a fresh episode each (the first call, then steady state).
fn step_once(
    pol: &mut Policy,
    frame: &[f32],
    a: &ActArgs,
    load_ms: f64,
    warm_ms: f64,
) -> Result<()> {
    pol.reset();
    let t1 = Instant::now();
    let first = pol.step(frame, a.instruction)?;
    let first_ms = ms(t1);
    pol.reset();
    let t2 = Instant::now();
    let st = pol.step(frame, a.instruction)?;
    let steady_ms = ms(t2);
    debug_assert_eq!(first.actions, st.actions);
    if let Some(p) = a.dump {
        let ids: Vec<u32> = if st.latent_ids.is_empty() {
            vec![0; pol.gpt.cfg.sequence_length * pol.gpt.cfg.per_latent_motion_len]
        } else {
            st.latent_ids.concat()
        };
        dump_forward(&pol.gpt, frame, a.instruction, &ids, a.opts.mlmp == 0, p)?;
        let mut d = Dump::default();
        let k = st.actions.len();
        d.f32("actions", &[k, pol.gpt.cfg.act_dim], &st.actions.concat());
        // Append the actions to the dump written above.
        let mut all = moto::checkpoint::read_safetensors(p)?;
        all.extend(std::mem::take(&mut d).into_map());
        write_atomic(p, |tmp| {
            moto::checkpoint::write_safetensors(tmp, &all, None)
        })?;
    }
    if a.json {
        println!(
            "{}",
            serde_json::json!({"actions": st.actions, "timing_ms": {"load": load_ms, "warm_up": warm_ms, "first_step": first_ms, "step": steady_ms}})
        );
    } else {
        for row in &st.actions {
            println!("{}", action_line(row));
        }
        eprintln!("step {steady_ms} ms (first call {first_ms} ms; load {load_ms} ms + pipeline warm-up {warm_ms} ms)");
    }
    Ok(())
}

/// The evaluation loop over an episode: a call's chunk of actions serves the frames after it,
/// one each, and the frame after the last of them calls again (the CALVIN and SIMPLER
/// evaluations execute a whole chunk before the next call; with the temporal ensemble a call
/// returns one action, so every frame calls).
fn run_episode(
    pol: &mut Policy,
    names: &[String],
    frames: &[Vec<f32>],
    a: &ActArgs,
    load_ms: f64,
    warm_ms: f64,
) -> Result<()> {
    pol.reset();
    let mut steps = Vec::with_capacity(frames.len());
    let mut call_ms = Vec::new();
    let pb = progress(frames.len(), false, "episode");
    for frame in frames {
        let t = Instant::now();
        let s = pol.select_action(frame, a.instruction)?;
        if s.called {
            call_ms.push(ms(t));
        }
        steps.push((s.called, s.action));
        if let Some(pb) = &pb {
            pb.inc(1);
        }
    }
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    let mut sorted = call_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    if a.json {
        let rows: Vec<serde_json::Value> = names
            .iter()
            .zip(&steps)
            .map(|(p, (call, act))| serde_json::json!({"frame": p, "call": call, "action": act}))
            .collect();
        println!(
            "{}",
            serde_json::json!({"steps": rows, "calls": call_ms.len(), "timing_ms": {"load": load_ms, "warm_up": warm_ms, "calls": call_ms, "median_call": median}})
        );
    } else {
        for (p, (call, act)) in names.iter().zip(&steps) {
            println!(
                "{}{} {}",
                p,
                if *call { " *" } else { "  " },
                action_line(act)
            );
        }
        eprintln!("{} frames, {} policy calls (marked *), median call {median} ms (load {load_ms} ms + pipeline warm-up {warm_ms} ms)", steps.len(), call_ms.len());
    }
    Ok(())
}
