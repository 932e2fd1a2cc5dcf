//! Every key and shape a converted model must hold, derived from its config
//! (moto-architecture.md §8), and the check that lists all mismatches in one error.

use super::TensorMap;
use crate::config::{
    Converted, Gpt2Config, MaeConfig, Model, MotoGptConfig, T5Config, TokenizerConfig, VitStack,
};
use crate::error::{Error, Result};
use std::collections::BTreeMap;

/// Name → shape.
pub type KeySpec = BTreeMap<String, Vec<usize>>;

fn put(spec: &mut KeySpec, name: String, shape: &[usize]) {
    spec.insert(name, shape.to_vec());
}

/// HF ViTLayer keys under `prefix.{i}`.
fn vit_layers(spec: &mut KeySpec, prefix: &str, v: &VitStack) {
    let (h, f) = (v.hidden, v.intermediate);
    for i in 0..v.layers {
        let p = format!("{prefix}.{i}");
        for n in ["query", "key", "value"] {
            put(spec, format!("{p}.attention.attention.{n}.weight"), &[h, h]);
            put(spec, format!("{p}.attention.attention.{n}.bias"), &[h]);
        }
        put(spec, format!("{p}.attention.output.dense.weight"), &[h, h]);
        put(spec, format!("{p}.attention.output.dense.bias"), &[h]);
        put(spec, format!("{p}.intermediate.dense.weight"), &[f, h]);
        put(spec, format!("{p}.intermediate.dense.bias"), &[f]);
        put(spec, format!("{p}.output.dense.weight"), &[h, f]);
        put(spec, format!("{p}.output.dense.bias"), &[h]);
        for n in ["layernorm_before", "layernorm_after"] {
            put(spec, format!("{p}.{n}.weight"), &[h]);
            put(spec, format!("{p}.{n}.bias"), &[h]);
        }
    }
}

/// ViTMAEModel encoder keys (no `vit.` prefix) under `prefix`.
pub fn mae_keys(spec: &mut KeySpec, prefix: &str, m: &MaeConfig) {
    let h = m.vit.hidden;
    put(spec, format!("{prefix}embeddings.cls_token"), &[1, 1, h]);
    put(
        spec,
        format!("{prefix}embeddings.position_embeddings"),
        &[1, m.num_patches() + 1, h],
    );
    put(
        spec,
        format!("{prefix}embeddings.patch_embeddings.projection.weight"),
        &[h, m.channels, m.patch_size, m.patch_size],
    );
    put(
        spec,
        format!("{prefix}embeddings.patch_embeddings.projection.bias"),
        &[h],
    );
    vit_layers(spec, &format!("{prefix}encoder.layer"), &m.vit);
    put(spec, format!("{prefix}layernorm.weight"), &[h]);
    put(spec, format!("{prefix}layernorm.bias"), &[h]);
}

/// T5EncoderModel keys under `prefix` (`shared.weight` only: the encoder embedding is tied).
pub fn t5_keys(spec: &mut KeySpec, prefix: &str, t: &T5Config) {
    let (d, inner) = (t.d_model, t.heads * t.d_kv);
    put(spec, format!("{prefix}shared.weight"), &[t.vocab, d]);
    for i in 0..t.layers {
        let p = format!("{prefix}encoder.block.{i}.layer");
        for n in ["q", "k", "v"] {
            put(spec, format!("{p}.0.SelfAttention.{n}.weight"), &[inner, d]);
        }
        put(spec, format!("{p}.0.SelfAttention.o.weight"), &[d, inner]);
        if i == 0 {
            put(
                spec,
                format!("{p}.0.SelfAttention.relative_attention_bias.weight"),
                &[t.buckets, t.heads],
            );
        }
        put(spec, format!("{p}.0.layer_norm.weight"), &[d]);
        if t.feed_forward_proj.starts_with("gated") {
            put(
                spec,
                format!("{p}.1.DenseReluDense.wi_0.weight"),
                &[t.d_ff, d],
            );
            put(
                spec,
                format!("{p}.1.DenseReluDense.wi_1.weight"),
                &[t.d_ff, d],
            );
        } else {
            put(
                spec,
                format!("{p}.1.DenseReluDense.wi.weight"),
                &[t.d_ff, d],
            );
        }
        put(
            spec,
            format!("{p}.1.DenseReluDense.wo.weight"),
            &[d, t.d_ff],
        );
        put(spec, format!("{p}.1.layer_norm.weight"), &[d]);
    }
    put(
        spec,
        format!("{prefix}encoder.final_layer_norm.weight"),
        &[d],
    );
}

/// Latent Motion Tokenizer keys (§8.2).
pub fn tokenizer_keys(spec: &mut KeySpec, c: &TokenizerConfig) {
    let mf = &c.m_former;
    let h = mf.vit.hidden;
    let seq = mf.query_num + 2 * mf.num_patches + 1;
    put(
        spec,
        "m_former.embeddings.latent_motion_token".into(),
        &[1, mf.query_num, h],
    );
    put(spec, "m_former.embeddings.sep_token".into(), &[1, 1, h]);
    put(
        spec,
        "m_former.embeddings.position_embeddings".into(),
        &[1, seq, h],
    );
    put(
        spec,
        "m_former.embeddings.token_type_embeddings".into(),
        &[2, h],
    );
    put(
        spec,
        "m_former.embeddings.projection.weight".into(),
        &[h, mf.input_hidden],
    );
    put(spec, "m_former.embeddings.projection.bias".into(), &[h]);
    vit_layers(spec, "m_former.encoder.layer", &mf.vit);
    put(spec, "m_former.layernorm.weight".into(), &[h]);
    put(spec, "m_former.layernorm.bias".into(), &[h]);
    let dh = c.decoder.vit.hidden;
    let cd = c.codebook_dim;
    put(
        spec,
        "vector_quantizer.embedding.weight".into(),
        &[c.codebook_size, cd],
    );
    put(spec, "vq_down_resampler.0.weight".into(), &[dh, h]);
    put(spec, "vq_down_resampler.0.bias".into(), &[dh]);
    put(spec, "vq_down_resampler.2.weight".into(), &[cd, dh]);
    put(spec, "vq_down_resampler.2.bias".into(), &[cd]);
    put(spec, "vq_up_resampler.0.weight".into(), &[cd, cd]);
    put(spec, "vq_up_resampler.0.bias".into(), &[cd]);
    put(spec, "vq_up_resampler.2.weight".into(), &[dh, cd]);
    put(spec, "vq_up_resampler.2.bias".into(), &[dh]);
    let d = &c.decoder;
    let p = "decoder.transformer.embeddings";
    put(
        spec,
        format!("{p}.position_embeddings"),
        &[1, d.num_patches, dh],
    );
    put(
        spec,
        format!("{p}.patch_embeddings.projection.weight"),
        &[dh, d.channels, d.patch_size, d.patch_size],
    );
    put(spec, format!("{p}.patch_embeddings.projection.bias"), &[dh]);
    put(
        spec,
        format!("{p}.query_pooling_layer.weight"),
        &[dh, d.query_num * dh],
    );
    put(spec, format!("{p}.query_pooling_layer.bias"), &[dh]);
    vit_layers(spec, "decoder.transformer.encoder.layer", &d.vit);
    put(spec, "decoder.transformer.layernorm.weight".into(), &[dh]);
    put(spec, "decoder.transformer.layernorm.bias".into(), &[dh]);
    let out = d.encoder_stride * d.encoder_stride * d.channels;
    put(spec, "decoder.decoder.0.weight".into(), &[out, dh, 1, 1]);
    put(spec, "decoder.decoder.0.bias".into(), &[out]);
}

fn gpt2_keys(spec: &mut KeySpec, g: &Gpt2Config) {
    let (e, f) = (g.n_embd, g.n_inner);
    put(spec, "model_causal_transformer.wte.weight".into(), &[1, e]);
    for i in 0..g.n_layer {
        let p = format!("model_causal_transformer.h.{i}");
        for n in ["ln_1", "ln_2"] {
            put(spec, format!("{p}.{n}.weight"), &[e]);
            put(spec, format!("{p}.{n}.bias"), &[e]);
        }
        put(spec, format!("{p}.attn.masked_bias"), &[]);
        put(spec, format!("{p}.attn.c_attn.weight"), &[e, 3 * e]);
        put(spec, format!("{p}.attn.c_attn.bias"), &[3 * e]);
        put(spec, format!("{p}.attn.c_proj.weight"), &[e, e]);
        put(spec, format!("{p}.attn.c_proj.bias"), &[e]);
        put(spec, format!("{p}.mlp.c_fc.weight"), &[e, f]);
        put(spec, format!("{p}.mlp.c_fc.bias"), &[f]);
        put(spec, format!("{p}.mlp.c_proj.weight"), &[f, e]);
        put(spec, format!("{p}.mlp.c_proj.bias"), &[e]);
    }
    put(spec, "model_causal_transformer.ln_f.weight".into(), &[e]);
    put(spec, "model_causal_transformer.ln_f.bias".into(), &[e]);
}

/// The GPT's causal buffers: stored in the official file, dropped by the converter.
pub fn is_causal_buffer(name: &str) -> bool {
    name.starts_with("model_causal_transformer.h.") && name.ends_with(".attn.bias")
}

/// Moto-GPT keys (§8.3), without the causal buffers.
pub fn moto_gpt_keys(spec: &mut KeySpec, c: &MotoGptConfig) {
    gpt2_keys(spec, &c.gpt);
    let h = c.hidden_size;
    put(spec, "embed_condition.weight".into(), &[1, h]);
    put(spec, "embed_lang.weight".into(), &[h, c.lang_feat_dim]);
    put(spec, "embed_lang.bias".into(), &[h]);
    put(spec, "embed_img.weight".into(), &[h, c.img_feat_dim]);
    put(spec, "embed_img.bias".into(), &[h]);
    put(spec, "embed_patch.weight".into(), &[h, c.patch_feat_dim]);
    put(spec, "embed_patch.bias".into(), &[h]);
    put(
        spec,
        "embed_latent_motion.weight".into(),
        &[c.codebook_size, h],
    );
    put(spec, "embed_ln.weight".into(), &[h]);
    put(spec, "embed_ln.bias".into(), &[h]);
    put(spec, "latent_motion_queries.weight".into(), &[1, h]);
    put(
        spec,
        "pred_latent_motion_head.weight".into(),
        &[c.codebook_size, h],
    );
    if c.act_pred {
        put(spec, "action_queries.weight".into(), &[1, h]);
        put(
            spec,
            "action_chunk_queries.weight".into(),
            &[c.sequence_length * c.chunk_size, h],
        );
    }
    let h2 = h / 2;
    put(spec, "pred_act_mlps.0.weight".into(), &[h2, h]);
    put(spec, "pred_act_mlps.0.bias".into(), &[h2]);
    put(spec, "pred_act_mlps.1.weight".into(), &[h2, h2]);
    put(spec, "pred_act_mlps.1.bias".into(), &[h2]);
    let arm = if c.pred_discrete_arm_action {
        3 * (c.act_dim - 1)
    } else {
        c.act_dim - 1
    };
    put(spec, "pred_arm_act.weight".into(), &[arm, h2]);
    put(spec, "pred_arm_act.bias".into(), &[arm]);
    put(spec, "pred_gripper_act.weight".into(), &[1, h2]);
    put(spec, "pred_gripper_act.bias".into(), &[1]);
}

/// Everything a converted folder with this config must contain.
pub fn expected(c: &Converted) -> KeySpec {
    let mut spec = KeySpec::new();
    match &c.model {
        Model::LatentMotionTokenizer(t) => {
            tokenizer_keys(&mut spec, t);
            mae_keys(&mut spec, &c.mae_prefix, &t.mae);
        }
        Model::MotoGpt(g) => {
            moto_gpt_keys(&mut spec, g);
            mae_keys(&mut spec, &c.mae_prefix, &g.mae);
            t5_keys(
                &mut spec,
                c.t5_prefix.as_deref().unwrap_or("model_lang."),
                &g.t5,
            );
        }
    }
    spec
}

/// Checks names and shapes, listing every missing, unexpected and misshapen key at once.
pub fn check(what: &str, spec: &KeySpec, tensors: &TensorMap) -> Result<()> {
    let mut problems = Vec::new();
    for (k, shape) in spec {
        match tensors.get(k) {
            None => problems.push(format!("missing `{k}` {shape:?}")),
            Some(t) if &t.shape != shape => {
                problems.push(format!("`{k}` has shape {:?}, expected {shape:?}", t.shape))
            }
            Some(_) => {}
        }
    }
    for k in tensors.keys() {
        if !spec.contains_key(k) {
            problems.push(format!("unexpected `{k}`"));
        }
    }
    if problems.is_empty() {
        return Ok(());
    }
    let n = problems.len();
    if n > 40 {
        problems.truncate(40);
        problems.push(format!("… and {} more", n - 40));
    }
    Err(Error::Input(format!(
        "{what}: {n} key problem(s):\n  {}",
        problems.join("\n  ")
    )))
}
