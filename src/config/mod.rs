//! The engine's model configuration: every size and constant a converted folder needs, written
//! by `moto convert` to `config.json` and read by the model loaders. Nothing is hard-coded
//! elsewhere: the released sizes and the tiny fixtures differ only here.

use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

mod validate;

/// A ViT-style encoder stack (HF `ViTLayer`: pre-norm, fused GELU MLP).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VitStack {
    pub hidden: usize,
    pub layers: usize,
    pub heads: usize,
    pub intermediate: usize,
    pub eps: f64,
    /// HF activation name ("gelu" = exact erf GELU).
    pub act: String,
}

impl VitStack {
    /// Output columns of the stack's widest matmul (the FFN up-projection or the fused QKV).
    pub fn widest_matmul(&self) -> usize {
        self.intermediate.max(3 * self.hidden)
    }
}

/// `facebook/vit-mae-large`'s encoder (ViTMAEModel with mask ratio 0, identity patch order).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MaeConfig {
    pub vit: VitStack,
    pub image_size: usize,
    pub patch_size: usize,
    pub channels: usize,
}

impl MaeConfig {
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// Image preprocessing: resize to size×size, then (x − mean)/std.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    pub size: usize,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MFormerConfig {
    pub vit: VitStack,
    pub query_num: usize,
    pub input_hidden: usize,
    /// Tokens per frame, CLS included.
    pub num_patches: usize,
}

impl MFormerConfig {
    /// Tokens of one pair: the queries, the first frame's tokens, a separator, the second's.
    pub fn seq_len(&self) -> usize {
        self.query_num + 2 * self.num_patches + 1
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DecoderConfig {
    pub vit: VitStack,
    pub query_num: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub channels: usize,
    pub encoder_stride: usize,
    pub num_patches: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TokenizerConfig {
    pub mae: MaeConfig,
    pub m_former: MFormerConfig,
    pub codebook_size: usize,
    pub codebook_dim: usize,
    pub decoder: DecoderConfig,
    pub preprocess: Preprocess,
}

/// T5 encoder (`t5-base`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct T5Config {
    pub d_model: usize,
    pub d_kv: usize,
    pub heads: usize,
    pub d_ff: usize,
    pub layers: usize,
    pub vocab: usize,
    pub buckets: usize,
    pub max_distance: usize,
    pub eps: f64,
    pub feed_forward_proj: String,
}

/// The GPT-2 trunk (`trajectory_gpt2.GPT2Model`, no position embeddings).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gpt2Config {
    pub n_embd: usize,
    pub n_layer: usize,
    pub n_head: usize,
    pub n_inner: usize,
    pub eps: f64,
    pub act: String,
    pub n_positions: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotoGptConfig {
    pub gpt: Gpt2Config,
    pub hidden_size: usize,
    pub act_dim: usize,
    pub sequence_length: usize,
    pub chunk_size: usize,
    pub per_latent_motion_len: usize,
    pub codebook_size: usize,
    pub latent_motion_pred: bool,
    pub act_pred: bool,
    pub img_feat_dim: usize,
    pub patch_feat_dim: usize,
    pub lang_feat_dim: usize,
    pub mask_latent_motion_probability: f64,
    pub pred_discrete_arm_action: bool,
    pub mae: MaeConfig,
    pub t5: T5Config,
    pub preprocess: Preprocess,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Model {
    LatentMotionTokenizer(TokenizerConfig),
    MotoGpt(MotoGptConfig),
}

impl Model {
    pub fn kind(&self) -> &'static str {
        match self {
            Model::LatentMotionTokenizer(_) => "latent_motion_tokenizer",
            Model::MotoGpt(c) if c.act_pred => "moto_gpt (fine-tuned, with action head)",
            Model::MotoGpt(_) => "moto_gpt (pre-trained)",
        }
    }
}

/// Where each part of a converted model came from.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Sources {
    pub official: String,
    pub mae: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t5: Option<String>,
}

/// `config.json` of a converted folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Converted {
    pub format_version: u32,
    /// Storage dtype of floating-point weights in model.safetensors ("f32" or "f16").
    pub dtype: String,
    pub model: Model,
    pub sources: Sources,
    /// Key prefix of the frozen MAE encoder (and T5 encoder) inside model.safetensors.
    pub mae_prefix: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t5_prefix: Option<String>,
    /// xxh3-128 (hex) of each other file of the folder, written by `moto convert` (format 2 on)
    /// and verified when the file is read.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub checksums: BTreeMap<String, String>,
}

/// Format 2 added `checksums`; format 1 folders still load, unverified, with a warning.
pub const FORMAT_VERSION: u32 = 2;

impl Converted {
    pub fn load(dir: &Path) -> Result<Converted> {
        let path = dir.join("config.json");
        if !path.exists() {
            return Err(Error::file(dir, "not a converted moto model folder (no config.json); convert official checkpoints with `moto convert`"));
        }
        let text = std::fs::read_to_string(&path).map_err(|e| Error::Io {
            path: path.clone(),
            source: e,
        })?;
        let c: Converted = serde_json::from_str(&text)
            .map_err(|e| Error::file(&path, format!("not a moto config: {e}")))?;
        if !(1..=FORMAT_VERSION).contains(&c.format_version) {
            return Err(Error::file(
                &path,
                format!(
                    "format version {} is not supported (expected {FORMAT_VERSION}); convert again",
                    c.format_version
                ),
            ));
        }
        c.validate(&path)?;
        if c.format_version < 2 {
            eprintln!("warning: {}: converted before checksums were recorded (format {}): its files are not verified; convert again to add them", dir.display(), c.format_version);
        }
        Ok(c)
    }

    /// The files whose checksums a converted folder of this model records.
    pub fn checksummed_files(&self) -> &'static [&'static str] {
        match self.model {
            Model::LatentMotionTokenizer(_) => &["model.safetensors"],
            Model::MotoGpt(_) => &["model.safetensors", "tokenizer.json"],
        }
    }
}

/// Configurations of the released models (for benchmarks with random weights; real folders
/// carry their own config.json).
pub mod presets {
    use super::*;

    fn vit(hidden: usize, layers: usize, heads: usize, intermediate: usize) -> VitStack {
        VitStack {
            hidden,
            layers,
            heads,
            intermediate,
            eps: 1e-12,
            act: "gelu".into(),
        }
    }

    pub fn imagenet_224() -> Preprocess {
        Preprocess {
            size: 224,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    }

    /// `facebook/vit-mae-large`.
    pub fn mae_large() -> MaeConfig {
        MaeConfig {
            vit: vit(1024, 24, 16, 4096),
            image_size: 224,
            patch_size: 16,
            channels: 3,
        }
    }

    /// `latent_motion_tokenizer_trained_on_{oxe,calvin}`.
    pub fn tokenizer() -> TokenizerConfig {
        TokenizerConfig {
            mae: mae_large(),
            m_former: MFormerConfig {
                vit: vit(768, 4, 12, 3072),
                query_num: 8,
                input_hidden: 1024,
                num_patches: 197,
            },
            codebook_size: 128,
            codebook_dim: 32,
            decoder: DecoderConfig {
                vit: vit(768, 12, 12, 3072),
                query_num: 8,
                image_size: 224,
                patch_size: 16,
                channels: 3,
                encoder_stride: 16,
                num_patches: 196,
            },
            preprocess: imagenet_224(),
        }
    }

    /// `t5-base` encoder.
    pub fn t5_base() -> T5Config {
        T5Config {
            d_model: 768,
            d_kv: 64,
            heads: 12,
            d_ff: 3072,
            layers: 12,
            vocab: 32128,
            buckets: 32,
            max_distance: 128,
            eps: 1e-6,
            feed_forward_proj: "relu".into(),
        }
    }

    /// `moto_gpt_pretrained_on_*` (act_pred false) or `moto_gpt_finetuned_on_*` (true);
    /// chunk 3 for OXE / RT-1, 5 for CALVIN.
    pub fn moto_gpt(act_pred: bool, chunk_size: usize) -> MotoGptConfig {
        MotoGptConfig {
            gpt: Gpt2Config {
                n_embd: 768,
                n_layer: 12,
                n_head: 12,
                n_inner: 3072,
                eps: 1e-5,
                act: "relu".into(),
                n_positions: 1024,
            },
            hidden_size: 768,
            act_dim: 7,
            sequence_length: 2,
            chunk_size,
            per_latent_motion_len: 8,
            codebook_size: 128,
            latent_motion_pred: true,
            act_pred,
            img_feat_dim: 1024,
            patch_feat_dim: 1024,
            lang_feat_dim: 768,
            mask_latent_motion_probability: 0.5,
            pred_discrete_arm_action: false,
            mae: mae_large(),
            t5: t5_base(),
            preprocess: imagenet_224(),
        }
    }
}
