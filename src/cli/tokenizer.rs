//! `moto tokenize`, `moto decode`, `moto imitate`.

use super::{progress, write_atomic, Dump};
use moto::error::{Error, Result};
use moto::image::{read_inputs, save_gif, to_rgb8, RgbImage};
use moto::models::tokenizer::LatentMotionTokenizer;
use moto::Gpu;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub struct TokenizeArgs<'a> {
    pub model: &'a Path,
    pub stride: usize,
    pub json: bool,
    pub inputs: &'a [PathBuf],
    pub dump: Option<&'a Path>,
    pub quiet: bool,
}

fn dump_encoded(
    d: &mut Dump,
    m: &LatentMotionTokenizer,
    e: &moto::models::tokenizer::Encoded,
    frames: usize,
) {
    let (s, q) = (m.image_size(), m.cfg.m_former.query_num);
    let pairs = e.ids.len();
    if let Some(x) = &e.dump {
        let mae = &m.cfg.mae;
        d.f32("pixels", &[frames, 3, s, s], &x.pixels);
        d.f32(
            "mae.last_hidden_state",
            &[frames, mae.num_patches() + 1, mae.vit.hidden],
            &x.mae,
        );
        d.f32(
            "m_former.last_hidden_state",
            &[pairs, m.m_former.seq_len(), m.cfg.m_former.vit.hidden],
            &x.m_former,
        );
        d.f32(
            "m_former.queries",
            &[pairs, q, m.cfg.m_former.vit.hidden],
            &x.queries,
        );
        d.f32("vq_down", &[pairs, q, m.cfg.codebook_dim], &x.vq_down);
        d.f32(
            "vq.distances",
            &[pairs, q, m.cfg.codebook_size],
            &x.distances,
        );
    }
    d.i64(
        "ids",
        &[pairs, q],
        e.ids.iter().flatten().map(|&v| v as i64),
    );
}

fn preprocess_all(m: &LatentMotionTokenizer, frames: &[RgbImage]) -> Result<Vec<Vec<f32>>> {
    frames
        .iter()
        .map(|f| f.preprocess(&m.cfg.preprocess))
        .collect()
}

pub fn tokenize(gpu: &Arc<Gpu>, a: &TokenizeArgs) -> Result<()> {
    if a.stride == 0 {
        return Err(Error::input("--stride must be at least 1"));
    }
    // Frames are read and checked before the model loads: a bad one fails at once.
    let kept = read_inputs(a.inputs, a.stride)?;
    if kept.len() < 2 {
        return Err(Error::input(format!(
            "tokenizing needs at least two frames, got {}",
            kept.len()
        )));
    }
    let m = LatentMotionTokenizer::load(gpu, a.model)?;
    let images: Vec<RgbImage> = kept.iter().map(|f| f.image.clone()).collect();
    let frames = preprocess_all(&m, &images)?;
    drop(images);
    let pb = progress(frames.len() - 1, a.quiet, "tokenizing");
    let enc = m.encode_with_progress(&frames, a.dump.is_some(), &mut |done, _| {
        if let Some(pb) = &pb {
            pb.set_position(done as u64)
        }
    })?;
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    if let Some(p) = a.dump {
        let mut d = Dump::default();
        dump_encoded(&mut d, &m, &enc, frames.len());
        d.write(p)?;
    }
    if a.json {
        let pairs: Vec<serde_json::Value> = enc
            .ids
            .iter()
            .enumerate()
            .map(|(k, ids)| serde_json::json!({"from": kept[k].name, "to": kept[k + 1].name, "ids": ids}))
            .collect();
        println!("{}", serde_json::json!({ "pairs": pairs }));
    } else {
        for ids in &enc.ids {
            println!(
                "{}",
                ids.iter().map(u8::to_string).collect::<Vec<_>>().join(" ")
            );
        }
    }
    Ok(())
}

/// Parses `3,17,...`: exactly `n` ids, each below `codebook`.
pub fn parse_ids(text: &str, n: usize, codebook: usize) -> Result<Vec<u8>> {
    let ids: Vec<i64> = text
        .split([',', ' '])
        .filter(|s| !s.trim().is_empty())
        .map(|s| {
            s.trim()
                .parse::<i64>()
                .map_err(|_| Error::input(format!("`{s}` is not an id")))
        })
        .collect::<Result<_>>()?;
    if ids.len() != n {
        return Err(Error::input(format!(
            "--ids needs {n} ids, got {}",
            ids.len()
        )));
    }
    ids.iter()
        .map(|&i| {
            if i < 0 || i as usize >= codebook {
                Err(Error::input(format!(
                    "id {i} is out of the codebook range 0..{}",
                    codebook - 1
                )))
            } else {
                Ok(i as u8)
            }
        })
        .collect()
}

pub fn decode(
    gpu: &Arc<Gpu>,
    model: &Path,
    frame: &Path,
    ids: &str,
    out: &Path,
    dump: Option<&Path>,
) -> Result<()> {
    let m = LatentMotionTokenizer::load(gpu, model)?;
    let ids = parse_ids(ids, m.cfg.decoder.query_num, m.cfg.codebook_size)?;
    let cond = RgbImage::load(frame)?.preprocess(&m.cfg.preprocess)?;
    let next = m
        .decode(std::slice::from_ref(&cond), std::slice::from_ref(&ids))?
        .remove(0);
    let img = to_rgb8(&next, &m.cfg.preprocess)?;
    if let Some(p) = dump {
        let s = m.image_size();
        let mut d = Dump::default();
        d.f32("pixels", &[1, 3, s, s], &cond);
        d.i64("ids", &[1, ids.len()], ids.iter().map(|&v| v as i64));
        d.f32("decoder.recons", &[1, 3, s, s], &next);
        d.write(p)?;
    }
    write_atomic(out, |tmp| img.save_png(tmp))?;
    println!("wrote {}", out.display());
    Ok(())
}

pub struct ImitateArgs<'a> {
    pub model: &'a Path,
    pub demo: &'a [PathBuf],
    pub frame: &'a Path,
    pub out: &'a Path,
    pub frames_dir: Option<&'a Path>,
    pub stride: usize,
    pub dump: Option<&'a Path>,
    pub quiet: bool,
}

/// Video imitation: the demo's motion tokens applied step by step to a new first frame, each
/// decoded frame fed back (normalized, unclamped) as the next condition frame.
pub fn imitate(gpu: &Arc<Gpu>, a: &ImitateArgs) -> Result<()> {
    let demo = read_inputs(a.demo, a.stride.max(1))?;
    if demo.len() < 2 {
        return Err(Error::input(format!(
            "the demo needs at least two frames, got {}",
            demo.len()
        )));
    }
    let m = LatentMotionTokenizer::load(gpu, a.model)?;
    let demo = preprocess_all(&m, &demo.into_iter().map(|f| f.image).collect::<Vec<_>>())?;
    let first = RgbImage::load(a.frame)?.preprocess(&m.cfg.preprocess)?;
    let pb = progress(demo.len() - 1, a.quiet, "imitating");
    let (enc, decoded) =
        moto::pipelines::imitate::imitate(&m, &demo, &first, a.dump.is_some(), |done| {
            if let Some(pb) = &pb {
                pb.set_position(done as u64)
            }
        })?;
    if let Some(pb) = pb {
        pb.finish_and_clear();
    }
    let out_frames = std::iter::once(&first)
        .chain(&decoded)
        .map(|f| to_rgb8(f, &m.cfg.preprocess))
        .collect::<Result<Vec<_>>>()?;
    let generated = decoded.concat();
    if let Some(p) = a.dump {
        let mut d = Dump::default();
        dump_encoded(&mut d, &m, &enc, demo.len());
        let s = m.image_size();
        d.f32("decoder.recons", &[enc.ids.len(), 3, s, s], &generated);
        d.write(p)?;
    }
    write_atomic(a.out, |tmp| save_gif(tmp, &out_frames, 250))?;
    if let Some(dir) = a.frames_dir {
        std::fs::create_dir_all(dir).map_err(|e| Error::Io {
            path: dir.into(),
            source: e,
        })?;
        for (k, f) in out_frames.iter().enumerate() {
            f.save_png(&dir.join(format!("frame_{k:03}.png")))?;
        }
    }
    println!("wrote {} ({} frames)", a.out.display(), out_frames.len());
    Ok(())
}
