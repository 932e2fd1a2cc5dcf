//! T5 encoder (`T5EncoderModel`): no embedding scaling, RMSNorm, relative-position bias from
//! block 0 shared by all blocks, no attention scaling, ReLU feed-forward.

use crate::config::T5Config;
use crate::error::{Error, Result};
use crate::gpu::{Gpu, Graph, Tensor};
use crate::nn::{Linear, Norm, Weights};
use crate::ops::attention::{self, Attention, RelBias};
use crate::ops::embed;
use crate::ops::matmul::{Act, WeightLayout};
use std::sync::Arc;

pub struct T5Block {
    pub layer_norm_0: Norm,
    /// q, k, v fused (no biases in T5).
    pub qkv: Linear,
    pub o: Linear,
    pub layer_norm_1: Norm,
    pub wi: Linear,
    pub wo: Linear,
}

pub struct T5Encoder {
    pub cfg: T5Config,
    pub shared: Tensor,
    /// relative_attention_bias of block 0, (buckets, heads) row-major.
    pub relative_attention_bias: Vec<f32>,
    pub blocks: Vec<T5Block>,
    pub final_layer_norm: Norm,
    gpu: Arc<Gpu>,
}

impl T5Encoder {
    pub fn load(gpu: &Arc<Gpu>, w: &Weights, prefix: &str, cfg: &T5Config) -> Result<Self> {
        let mut blocks = Vec::with_capacity(cfg.layers);
        for i in 0..cfg.layers {
            let p = format!("{prefix}encoder.block.{i}.layer");
            let qkv: Vec<String> = ["q", "k", "v"]
                .iter()
                .map(|n| format!("{p}.0.SelfAttention.{n}"))
                .collect();
            blocks.push(T5Block {
                layer_norm_0: Norm::rms_norm(gpu, w, &format!("{p}.0.layer_norm"), cfg.eps)?,
                qkv: Linear::load_fused(gpu, w, &qkv)?,
                o: Linear::load(
                    gpu,
                    w,
                    &format!("{p}.0.SelfAttention.o"),
                    WeightLayout::OutIn,
                )?,
                layer_norm_1: Norm::rms_norm(gpu, w, &format!("{p}.1.layer_norm"), cfg.eps)?,
                wi: Linear::load(
                    gpu,
                    w,
                    &format!("{p}.1.DenseReluDense.wi"),
                    WeightLayout::OutIn,
                )?,
                wo: Linear::load(
                    gpu,
                    w,
                    &format!("{p}.1.DenseReluDense.wo"),
                    WeightLayout::OutIn,
                )?,
            });
        }
        Ok(T5Encoder {
            shared: w.upload(gpu, &format!("{prefix}shared.weight"))?,
            relative_attention_bias: w.f32(&format!(
                "{prefix}encoder.block.0.layer.0.SelfAttention.relative_attention_bias.weight"
            ))?,
            blocks,
            final_layer_norm: Norm::rms_norm(
                gpu,
                w,
                &format!("{prefix}encoder.final_layer_norm"),
                cfg.eps,
            )?,
            cfg: cfg.clone(),
            gpu: gpu.clone(),
        })
    }

    /// ids and mask (batch, len), u32 → last_hidden_state (batch·len, d_model).
    /// Padding (mask 0) is masked as a key only, as in HF.
    pub fn forward(
        &self,
        g: &mut Graph,
        ids: &[u32],
        mask: &[u32],
        batch: usize,
        len: usize,
    ) -> Result<Tensor> {
        let c = &self.cfg;
        if ids.len() != batch * len || mask.len() != ids.len() || len == 0 {
            return Err(Error::shape(format!(
                "T5: {} ids / {} mask values for {batch}x{len}",
                ids.len(),
                mask.len()
            )));
        }
        embed::check_ids(ids, c.vocab, "T5 token ids")?;
        let idt = self.gpu.input_u32("t5.ids", ids, &[ids.len()])?;
        let keep = self.gpu.input_u32("t5.mask", mask, &[batch, len])?;
        let rel = RelBias::t5(
            &self.gpu,
            &self.relative_attention_bias,
            c.buckets,
            c.heads,
            c.max_distance,
            len,
            len,
            true,
        )?;
        let inner = c.heads * c.d_kv;
        let mut x = embed::gather(g, &self.shared, &idt)?;
        for b in &self.blocks {
            let a = b.layer_norm_0.forward(g, &x)?;
            let qkv = b.qkv.forward(g, &a, None, None)?;
            let mut att = Attention::fused_qkv(&qkv, batch, len, c.heads, c.d_kv, 1.0);
            att.key_keep = Some((&keep, len));
            att.rel = Some(&rel);
            let ctx = attention::attention(g, &att)?.reshape(&[batch * len, inner])?;
            let h = b.o.forward(g, &ctx, None, Some(&x))?;
            let m = b.layer_norm_1.forward(g, &h)?;
            let f = b.wi.forward(g, &m, Some(Act::Relu), None)?;
            x = b.wo.forward(g, &f, None, Some(&h))?;
        }
        self.final_layer_norm.forward(g, &x)
    }
}
