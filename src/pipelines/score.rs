//! Teacher-forced log-likelihood of latent-motion token sequences: the paper's
//! trajectory-rationality signal.

use super::generate::full_forward;
use crate::error::{Error, Result};
use crate::models::moto_gpt::MotoGpt;
use crate::models::tokenizer::LatentMotionTokenizer;

#[derive(Clone, Debug, PartialEq)]
pub struct Score {
    /// Ids of every consecutive frame pair.
    pub ids: Vec<Vec<u8>>,
    /// log p(id) per token, one row per pair.
    pub per_token: Vec<Vec<f32>>,
    /// Sum over each pair's tokens.
    pub per_step: Vec<f32>,
    pub total: f64,
}

/// log_softmax(row)[target] in f64.
fn log_softmax_at(row: &[f32], target: usize) -> f32 {
    let m = row.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
    let s: f64 = row.iter().map(|&v| (v as f64 - m).exp()).sum();
    (row[target] as f64 - m - s.ln()) as f32
}

/// Log-likelihoods of up to `sequence_length` steps of ids given a context frame.
pub fn score_steps(
    gpt: &MotoGpt,
    frame: &[f32],
    instruction: &str,
    steps: &[Vec<u8>],
) -> Result<Vec<Vec<f32>>> {
    let (t, nl, c) = (
        gpt.cfg.sequence_length,
        gpt.cfg.per_latent_motion_len,
        gpt.cfg.codebook_size,
    );
    if steps.is_empty() || steps.len() > t || steps.iter().any(|s| s.len() != nl) {
        return Err(Error::input(format!(
            "scoring takes 1..={t} steps of {nl} ids"
        )));
    }
    let mut ids = vec![0u32; t * nl];
    for (s, row) in steps.iter().enumerate() {
        for (g, &v) in row.iter().enumerate() {
            ids[s * nl + g] = v as u32;
        }
    }
    let p = gpt.prepare(frame, instruction, false)?;
    let out = full_forward(gpt, &p, &ids, false)?;
    Ok(steps
        .iter()
        .enumerate()
        .map(|(s, row)| {
            row.iter()
                .enumerate()
                .map(|(g, &id)| {
                    log_softmax_at(
                        &out.latent_logits[(s * nl + g) * c..(s * nl + g + 1) * c],
                        id as usize,
                    )
                })
                .collect()
        })
        .collect())
}

/// Tokenizes `frames` into consecutive pairs and scores them in windows of `sequence_length`
/// pairs, each window's first frame as the context frame (as in training).
pub fn score_frames(
    gpt: &MotoGpt,
    tok: &LatentMotionTokenizer,
    frames: &[Vec<f32>],
    instruction: &str,
) -> Result<Score> {
    let ids = tok.tokenize(frames)?;
    let t = gpt.cfg.sequence_length;
    let mut per_token = Vec::with_capacity(ids.len());
    for (w, window) in ids.chunks(t).enumerate() {
        per_token.extend(score_steps(gpt, &frames[w * t], instruction, window)?);
    }
    let per_step: Vec<f32> = per_token
        .iter()
        .map(|r| r.iter().map(|&v| v as f64).sum::<f64>() as f32)
        .collect();
    let total = per_token.iter().flatten().map(|&v| v as f64).sum();
    Ok(Score {
        ids,
        per_token,
        per_step,
        total,
    })
}
