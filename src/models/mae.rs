//! Frozen ViT-MAE encoder (`ViTMAEModel`, mask ratio 0) with the identity patch order: the
//! official code permutes patches randomly on every call; we keep them row-major, which is
//! deterministic and what the fixtures were made with.

use super::place_rows;
use crate::config::MaeConfig;
use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Graph, Tensor};
use crate::nn::vit::VitEncoder;
use crate::nn::{Linear, Norm, Weights};
use crate::ops::matmul::{self, Epilogue, MatmulArgs, Variant, WeightLayout};
use crate::ops::patch;

pub struct Mae {
    pub cfg: MaeConfig,
    /// Conv2d(3 → hidden, P, stride P) as a matmul over im2col rows.
    pub patch_embeddings: Linear,
    /// cls_token + `position_embeddings[0]` (hidden).
    pub cls_pos: Tensor,
    /// position_embeddings[1..] (P, hidden).
    pub position_embeddings: Tensor,
    pub encoder: VitEncoder,
    pub layernorm: Norm,
}

impl Mae {
    pub fn load(gpu: &Gpu, w: &Weights, prefix: &str, cfg: &MaeConfig) -> Result<Self> {
        let h = cfg.vit.hidden;
        let pos = w.f32(&format!("{prefix}embeddings.position_embeddings"))?;
        let cls = w.f32(&format!("{prefix}embeddings.cls_token"))?;
        let cls_pos: Vec<f32> = cls.iter().zip(&pos[..h]).map(|(c, p)| c + p).collect();
        let p = cfg.num_patches();
        Ok(Mae {
            patch_embeddings: Linear::load(
                gpu,
                w,
                &format!("{prefix}embeddings.patch_embeddings.projection"),
                WeightLayout::OutIn,
            )?,
            cls_pos: gpu.upload_f32("mae.cls_pos", &cls_pos, &[h])?,
            position_embeddings: gpu.upload_f32("mae.pos", &pos[h..], &[p, h])?,
            encoder: VitEncoder::load(gpu, w, &format!("{prefix}encoder.layer"), &cfg.vit)?,
            layernorm: Norm::layer_norm(gpu, w, &format!("{prefix}layernorm"), cfg.vit.eps)?,
            cfg: cfg.clone(),
        })
    }

    /// pixels (B, 3, S, S) normalized → last_hidden_state (B·(1+P), hidden), CLS first per frame.
    pub fn forward(&self, g: &mut Graph, pixels: &Tensor) -> Result<Tensor> {
        let s = self.cfg.image_size;
        if pixels.shape.len() != 4 || pixels.shape[1..] != [self.cfg.channels, s, s] {
            return Err(Error::shape(format!(
                "MAE expects (B, {}, {s}, {s}) pixels, got {:?}",
                self.cfg.channels, pixels.shape
            )));
        }
        let b = pixels.shape[0];
        let (p, h) = (self.cfg.num_patches(), self.cfg.vit.hidden);
        let n = p + 1;
        let cols = patch::im2col(g, pixels, self.cfg.patch_size)?;
        let x = g.gpu.alloc(&[b * n, h], DType::F32)?;
        place_rows(g, &self.cls_pos, 0, 0, &x, b, n, 0, 1, h)?;
        // Patch embeddings + positions, written straight into rows 1.. of every frame.
        let rows = x.offset_view(h, &[b * n - 1, h]);
        let w = &self.patch_embeddings.w;
        matmul::record(
            g,
            &MatmulArgs {
                x: &cols,
                w,
                y: &rows,
                m: p,
                batch: b,
                ldx: w.k,
                ldy: h,
                sx: p * w.k,
                sb: 0,
                sy: n * h,
                ldr: h,
                sr: 0,
                epi: Epilogue {
                    act: None,
                    residual: Some(&self.position_embeddings),
                },
                variant: Variant::Auto,
            },
        )?;
        let enc = self.encoder.forward(g, &x, b, n)?;
        self.layernorm.forward(g, &enc)
    }
}
