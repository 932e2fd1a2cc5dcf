//! M-Former: 8 learnable queries + condition frame + SEP + target frame → ViT encoder; the
//! first `query_num` outputs are the motion features. Slot layout: queries, cond CLS +
//! patches, SEP, target CLS + patches; learned positions; token-type row 0 on every slot
//! (the official legacy behaviour).

use super::place_rows;
use crate::config::MFormerConfig;
use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Graph, Tensor};
use crate::nn::vit::{first_rows, VitEncoder};
use crate::nn::{Linear, Norm, Weights};
use crate::ops::elementwise;
use crate::ops::matmul::WeightLayout;

pub struct MFormer {
    pub cfg: MFormerConfig,
    pub latent_motion_token: Tensor,
    pub sep_token: Tensor,
    /// position_embeddings + `token_type_embeddings[0]`, (seq, hidden).
    pub position_and_type: Tensor,
    pub projection: Linear,
    pub encoder: VitEncoder,
    pub layernorm: Norm,
}

/// What the M-Former computes for a batch of pairs.
pub struct MFormerOut {
    /// Final-LayerNorm output (B·seq, hidden), when asked for (`full`).
    pub last_hidden_state: Option<Tensor>,
    /// The first `query_num` rows of every sequence (B·query_num, hidden).
    pub queries: Tensor,
}

impl MFormer {
    pub fn seq_len(&self) -> usize {
        self.cfg.seq_len()
    }

    pub fn load(gpu: &Gpu, w: &Weights, cfg: &MFormerConfig) -> Result<Self> {
        let h = cfg.vit.hidden;
        let pos = w.f32("m_former.embeddings.position_embeddings")?;
        let tt = w.f32("m_former.embeddings.token_type_embeddings")?;
        let pt: Vec<f32> = pos.iter().enumerate().map(|(i, p)| p + tt[i % h]).collect();
        let seq = pos.len() / h;
        Ok(MFormer {
            latent_motion_token: w.upload(gpu, "m_former.embeddings.latent_motion_token")?,
            sep_token: w.upload(gpu, "m_former.embeddings.sep_token")?,
            position_and_type: gpu.upload_f32("m_former.pos+type", &pt, &[seq, h])?,
            projection: Linear::load(
                gpu,
                w,
                "m_former.embeddings.projection",
                WeightLayout::OutIn,
            )?,
            encoder: VitEncoder::load(gpu, w, "m_former.encoder.layer", &cfg.vit)?,
            layernorm: Norm::layer_norm(gpu, w, "m_former.layernorm", cfg.vit.eps)?,
            cfg: cfg.clone(),
        })
    }

    /// `frames`: MAE output (F·T, in) of F frames of T tokens; pairs are (frame k, frame k+1)
    /// for k in 0..F−1, so every frame is encoded and projected once. Without `full`, the last
    /// layer computes only the query slots (the motion features are all a tokenizer reads).
    pub fn forward(
        &self,
        g: &mut Graph,
        frames: &Tensor,
        num_frames: usize,
        full: bool,
    ) -> Result<MFormerOut> {
        let (q, t, h) = (
            self.cfg.query_num,
            self.cfg.num_patches,
            self.cfg.vit.hidden,
        );
        if num_frames < 2 || frames.rows() != num_frames * t {
            return Err(Error::shape(format!(
                "M-Former over {num_frames} frames of {t} tokens, input {:?}",
                frames.shape
            )));
        }
        let b = num_frames - 1;
        let seq = self.seq_len();
        let proj = self.projection.forward(g, frames, None, None)?;
        let s = g.gpu.alloc(&[b * seq, h], DType::F32)?;
        place_rows(g, &self.latent_motion_token, 0, 0, &s, b, seq, 0, q, h)?;
        place_rows(g, &proj, 0, t * h, &s, b, seq, q, t, h)?;
        place_rows(g, &self.sep_token, 0, 0, &s, b, seq, q + t, 1, h)?;
        place_rows(g, &proj, t * h, t * h, &s, b, seq, q + t + 1, t, h)?;
        let s = elementwise::add(g, &s, &self.position_and_type)?;
        if !full {
            let enc = self.encoder.forward_keep(g, &s, b, seq, q)?;
            return Ok(MFormerOut {
                last_hidden_state: None,
                queries: self.layernorm.forward(g, &enc)?,
            });
        }
        let enc = self.encoder.forward(g, &s, b, seq)?;
        let out = self.layernorm.forward(g, &enc)?;
        let queries = first_rows(g, &out, b, seq, q)?;
        Ok(MFormerOut {
            last_hidden_state: Some(out),
            queries,
        })
    }
}
