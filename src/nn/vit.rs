//! The HF ViT encoder layer (ViTMAE, M-Former and the LMT decoder share it): pre-norm,
//! h = x + Wo·Attn(LN_before(x)), x' = h + W2·GELU(W1·LN_after(h)).

use super::{act_of, Linear, Norm, Weights};
use crate::config::VitStack;
use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Graph, Tensor};
use crate::ops::attention::{self, Attention};
use crate::ops::elementwise::{copy_box, CopyBox};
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
            let qkv: Vec<String> = ["query", "key", "value"]
                .iter()
                .map(|n| format!("{p}.attention.attention.{n}"))
                .collect();
            layers.push(VitLayer {
                layernorm_before: Norm::layer_norm(
                    gpu,
                    w,
                    &format!("{p}.layernorm_before"),
                    cfg.eps,
                )?,
                qkv: Linear::load_fused(gpu, w, &qkv)?,
                attention_output: Linear::load(
                    gpu,
                    w,
                    &format!("{p}.attention.output.dense"),
                    WeightLayout::OutIn,
                )?,
                layernorm_after: Norm::layer_norm(
                    gpu,
                    w,
                    &format!("{p}.layernorm_after"),
                    cfg.eps,
                )?,
                intermediate: Linear::load(
                    gpu,
                    w,
                    &format!("{p}.intermediate.dense"),
                    WeightLayout::OutIn,
                )?,
                output: Linear::load(gpu, w, &format!("{p}.output.dense"), WeightLayout::OutIn)?,
            });
        }
        Ok(VitEncoder {
            layers,
            heads: cfg.heads,
            hidden: cfg.hidden,
            act: act_of(&cfg.act)?,
        })
    }

    /// x: (B·N, hidden) → (B·N, hidden), full bidirectional attention within each of B sequences.
    pub fn forward(&self, g: &mut Graph, x: &Tensor, batch: usize, n: usize) -> Result<Tensor> {
        self.forward_keep(g, x, batch, n, n)
    }

    /// [`Self::forward`] whose last layer computes only the first `keep` rows of each sequence
    /// (their keys and values still span all n rows): (B·keep, hidden). A reader of a few rows
    /// (the M-Former's queries) skips the rest's attention output, LayerNorm and FFN there.
    pub fn forward_keep(
        &self,
        g: &mut Graph,
        x: &Tensor,
        batch: usize,
        n: usize,
        keep: usize,
    ) -> Result<Tensor> {
        if keep == 0 || keep > n || x.rows() != batch * n {
            return Err(Error::shape(format!(
                "ViT over {batch} x {n} rows keeping {keep}, input {:?}",
                x.shape
            )));
        }
        let h = self.hidden;
        let d = h / self.heads;
        let scale = 1.0 / (d as f32).sqrt();
        let mut x = x.clone();
        for (i, l) in self.layers.iter().enumerate() {
            let rows = if i + 1 == self.layers.len() { keep } else { n };
            let a = l.layernorm_before.forward(g, &x)?;
            let qkv = l.qkv.forward(g, &a, None, None)?;
            let mut att = Attention::fused_qkv(&qkv, batch, n, self.heads, d, scale);
            att.nq = rows;
            let ctx = attention::attention(g, &att)?.reshape(&[batch * rows, h])?;
            let res = if rows == n {
                x
            } else {
                first_rows(g, &x, batch, n, rows)?
            };
            let hid = l.attention_output.forward(g, &ctx, None, Some(&res))?;
            let b = l.layernorm_after.forward(g, &hid)?;
            let f = l.intermediate.forward(g, &b, Some(self.act), None)?;
            x = l.output.forward(g, &f, None, Some(&hid))?;
        }
        Ok(x)
    }
}

/// Rows [0, keep) of each of B sequences of n rows of x (B·n, h), gathered into (B·keep, h).
pub fn first_rows(
    g: &mut Graph,
    x: &Tensor,
    batch: usize,
    n: usize,
    keep: usize,
) -> Result<Tensor> {
    let h = x.cols();
    let out = g.gpu.alloc(&[batch * keep, h], DType::F32)?;
    copy_box(
        g,
        x,
        &out,
        &CopyBox {
            n: [1, batch, keep, h],
            src_strides: [0, n * h, h, 1],
            src_off: 0,
            dst_strides: [0, keep * h, h, 1],
            dst_off: 0,
        },
    )?;
    Ok(out)
}
