//! LMT decoder ("the simulator"): codebook vectors → vq_up → one pooled vector added to every
//! patch embedding of the condition frame → ViT → 1×1 conv → pixel shuffle → next frame
//! (normalized space, unclamped).

use crate::config::DecoderConfig;
use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Graph, Tensor};
use crate::nn::vit::VitEncoder;
use crate::nn::{Linear, Norm, Weights};
use crate::ops::matmul::{Act, WeightLayout};
use crate::ops::{elementwise, patch};

pub struct Decoder {
    pub cfg: DecoderConfig,
    pub vq_up_0: Linear,
    pub vq_up_2: Linear,
    pub query_pooling_layer: Linear,
    pub patch_embeddings: Linear,
    pub position_embeddings: Tensor,
    pub encoder: VitEncoder,
    pub layernorm: Norm,
    /// decoder.decoder.0, the 1×1 conv (hidden → stride²·channels).
    pub conv: Linear,
}

impl Decoder {
    pub fn load(gpu: &Gpu, w: &Weights, cfg: &DecoderConfig) -> Result<Self> {
        let p = "decoder.transformer";
        let pos = w.get(&format!("{p}.embeddings.position_embeddings"))?;
        Ok(Decoder {
            vq_up_0: Linear::load(gpu, w, "vq_up_resampler.0", WeightLayout::OutIn)?,
            vq_up_2: Linear::load(gpu, w, "vq_up_resampler.2", WeightLayout::OutIn)?,
            query_pooling_layer: Linear::load(
                gpu,
                w,
                &format!("{p}.embeddings.query_pooling_layer"),
                WeightLayout::OutIn,
            )?,
            patch_embeddings: Linear::load(
                gpu,
                w,
                &format!("{p}.embeddings.patch_embeddings.projection"),
                WeightLayout::OutIn,
            )?,
            position_embeddings: gpu.upload_f32(
                "decoder.pos",
                &pos.to_f32()?,
                &[cfg.num_patches, cfg.vit.hidden],
            )?,
            encoder: VitEncoder::load(gpu, w, &format!("{p}.encoder.layer"), &cfg.vit)?,
            layernorm: Norm::layer_norm(gpu, w, &format!("{p}.layernorm"), cfg.vit.eps)?,
            conv: Linear::load(gpu, w, "decoder.decoder.0", WeightLayout::OutIn)?,
            cfg: cfg.clone(),
        })
    }

    /// cond (B, 3, S, S) normalized, codes (B·query_num, codebook_dim) → (B, 3, S, S).
    pub fn forward(&self, g: &mut Graph, cond: &Tensor, codes: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let b = cond.shape[0];
        let (h, np, q) = (c.vit.hidden, c.num_patches, c.query_num);
        if codes.rows() != b * q {
            return Err(Error::shape(format!(
                "decoder: {} code rows for {b} frames of {q} tokens",
                codes.rows()
            )));
        }
        let u = self.vq_up_0.forward(g, codes, Some(Act::Tanh), None)?;
        let u = self
            .vq_up_2
            .forward(g, &u, None, None)?
            .reshape(&[b, q * h])?;
        let pooled = self.query_pooling_layer.forward(g, &u, None, None)?;
        // Every patch of frame b gets pooled[b]: broadcast it over the patches as the residual.
        let fused = g.gpu.alloc(&[b * np, h], DType::F32)?;
        elementwise::copy_box(
            g,
            &pooled,
            &fused,
            &elementwise::CopyBox {
                n: [1, b, np, h],
                src_strides: [0, h, 0, 1],
                src_off: 0,
                dst_strides: [0, np * h, h, 1],
                dst_off: 0,
            },
        )?;
        let cols = patch::im2col(g, cond, c.patch_size)?;
        let x = self
            .patch_embeddings
            .forward(g, &cols, None, Some(&fused))?;
        let x = elementwise::add(g, &x, &self.position_embeddings)?;
        let enc = self.encoder.forward(g, &x, b, np)?;
        let enc = self.layernorm.forward(g, &enc)?;
        let y = self.conv.forward(g, &enc, None, None)?;
        let grid = c.image_size / c.patch_size;
        patch::pixel_shuffle(g, &y, b, c.channels, grid, grid, c.encoder_stride)
    }
}
