//! The HF ViT encoder layer (ViTMAE, M-Former and the LMT decoder share it): pre-norm,
//! h = x + Wo·Attn(LN_before(x)), x' = h + W2·GELU(W1·LN_after(h)).

use super::{act_of, Linear, Norm, Weights};
use crate::config::VitStack;
use crate::error::Result;
use crate::gpu::{Gpu, Graph, Tensor};
use crate::ops::attention::{self, Attention};
use crate::ops::matmul::{Act, WeightLayout};

pub struct VitLayer {
    pub layernorm_before: Norm,
    /// query, key and value fused into one (h → 3h) projection.
    pub qkv: Linear,
    pub attention_output: Linear,
    pub layernorm_after: Norm,
    pub intermediate: Linear,
    pub output: Linear,
}

pub struct VitEncoder {
    pub layers: Vec<VitLayer>,
    pub heads: usize,
    pub hidden: usize,
    pub act: Act,
}

impl VitEncoder {
    /// Loads `{prefix}.{i}.*` for every layer of `cfg`.
    pub fn load(gpu: &Gpu, w: &Weights, prefix: &str, cfg: &VitStack) -> Result<Self> {
        let mut layers = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let p = format!("{prefix}.{i}");
            let qkv: Vec<String> = ["query", "key", "value"].iter().map(|n| format!("{p}.attention.attention.{n}")).collect();
            layers.push(VitLayer {
                layernorm_before: Norm::layer_norm(gpu, w, &format!("{p}.layernorm_before"), cfg.eps)?,
                qkv: Linear::load_fused(gpu, w, &qkv)?,
                attention_output: Linear::load(gpu, w, &format!("{p}.attention.output.dense"), WeightLayout::OutIn)?,
                layernorm_after: Norm::layer_norm(gpu, w, &format!("{p}.layernorm_after"), cfg.eps)?,
                intermediate: Linear::load(gpu, w, &format!("{p}.intermediate.dense"), WeightLayout::OutIn)?,
                output: Linear::load(gpu, w, &format!("{p}.output.dense"), WeightLayout::OutIn)?,
            });
        }
        Ok(VitEncoder { layers, heads: cfg.heads, hidden: cfg.hidden, act: act_of(&cfg.act)? })
    }

    /// x: (B·N, hidden) → (B·N, hidden), full bidirectional attention within each of B sequences.
    pub fn forward(&self, g: &mut Graph, x: &Tensor, batch: usize, n: usize) -> Result<Tensor> {
        let h = self.hidden;
        let d = h / self.heads;
        let scale = 1.0 / (d as f32).sqrt();
        let mut x = x.clone();
        for l in &self.layers {
            let a = l.layernorm_before.forward(g, &x)?;
            let qkv = l.qkv.forward(g, &a, None, None)?;
            let att = Attention::fused_qkv(&qkv, batch, n, self.heads, d, scale);
            let ctx = attention::attention(g, &att)?.reshape(&[batch * n, h])?;
            let hid = l.attention_output.forward(g, &ctx, None, Some(&x))?;
            let b = l.layernorm_after.forward(g, &hid)?;
            let f = l.intermediate.forward(g, &b, Some(self.act), None)?;
            x = l.output.forward(g, &f, None, Some(&hid))?;
        }
        Ok(x)
    }
}
