//! `moto convert`: an official Moto checkpoint folder + the HF MAE (and T5) folders → one
//! converted folder (`config.json`, `model.safetensors`, `tokenizer.json` for GPTs).
//! Keys keep their official names; the frozen encoders go under `mae_prefix` / `t5_prefix`.
//! Output is written under a temporary name and renamed at the end, so a failed conversion
//! never leaves a half-written model behind.

use super::keys::{self, is_causal_buffer};
use super::yaml::Doc;
use super::{read_weights, write_safetensors, HostDType, HostTensor, TensorMap};
use crate::config::*;
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

pub const MAE_PREFIX_TOKENIZER: &str = "image_encoder.";
pub const MAE_PREFIX_GPT: &str = "model_vision.";
pub const T5_PREFIX: &str = "model_lang.";

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoreDType {
    F32,
    F16,
}

#[derive(Clone, Debug)]
pub struct ConvertOptions {
    pub official: PathBuf,
    pub mae: PathBuf,
    pub t5: Option<PathBuf>,
    pub out: PathBuf,
    pub dtype: StoreDType,
    pub force: bool,
}

/// What a conversion produced.
#[derive(Debug)]
pub struct Report {
    pub kind: &'static str,
    pub tensors: usize,
    pub params: usize,
    pub dropped: Vec<String>,
}

fn vit_stack(d: &Doc, p: &[&str]) -> Result<VitStack> {
    let k = |name: &'static str| -> Vec<&str> { p.iter().copied().chain([name]).collect() };
    Ok(VitStack {
        hidden: d.usize(&k("hidden_size"))?,
        layers: d.usize(&k("num_hidden_layers"))?,
        heads: d.usize(&k("num_attention_heads"))?,
        intermediate: d.usize(&k("intermediate_size"))?,
        eps: d.f64_or(&k("layer_norm_eps"), 1e-12)?,
        act: d.str_or(&k("hidden_act"), "gelu")?,
    })
}

fn check_heads(what: &str, v: &VitStack) -> Result<()> {
    if v.heads == 0 || !v.hidden.is_multiple_of(v.heads) {
        return Err(Error::input(format!(
            "{what}: hidden size {} is not divisible by {} heads",
            v.hidden, v.heads
        )));
    }
    if v.act != "gelu" && v.act != "gelu_new" && v.act != "relu" {
        return Err(Error::input(format!(
            "{what}: activation `{}` is not supported",
            v.act
        )));
    }
    Ok(())
}

/// The MAE encoder config from an HF `facebook/vit-mae-large`-style folder.
pub fn mae_config(dir: &Path) -> Result<(MaeConfig, Preprocess)> {
    let cfg = Doc::load(&dir.join("config.json"))?;
    let vit = vit_stack(&cfg, &[])?;
    check_heads("MAE", &vit)?;
    let mae = MaeConfig {
        vit,
        image_size: cfg.usize(&["image_size"])?,
        patch_size: cfg.usize(&["patch_size"])?,
        channels: cfg.usize_or(&["num_channels"], 3)?,
    };
    if mae.patch_size == 0 || !mae.image_size.is_multiple_of(mae.patch_size) || mae.channels != 3 {
        return Err(Error::file(
            dir.join("config.json"),
            "image_size must be a multiple of patch_size, with 3 channels",
        ));
    }
    let pp_path = dir.join("preprocessor_config.json");
    let pre = if pp_path.exists() {
        let pp = Doc::load(&pp_path)?;
        let size = if pp.has(&["size", "height"]) {
            let (h, w) = (
                pp.usize(&["size", "height"])?,
                pp.usize(&["size", "width"])?,
            );
            if h != w {
                return Err(Error::file(
                    &pp_path,
                    format!("non-square size {h}x{w} is not supported"),
                ));
            }
            h
        } else if pp.has(&["size", "shortest_edge"]) {
            pp.usize(&["size", "shortest_edge"])?
        } else {
            pp.usize(&["size"])?
        };
        Preprocess {
            size,
            mean: pp.f32x3(&["image_mean"])?,
            std: pp.f32x3(&["image_std"])?,
        }
    } else {
        // ViTImageProcessor defaults for MAE checkpoints: ImageNet statistics.
        Preprocess {
            size: mae.image_size,
            mean: [0.485, 0.456, 0.406],
            std: [0.229, 0.224, 0.225],
        }
    };
    if pre.size != mae.image_size {
        return Err(Error::file(
            &pp_path,
            format!(
                "preprocessor size {} differs from the encoder's image_size {}",
                pre.size, mae.image_size
            ),
        ));
    }
    Ok((mae, pre))
}

pub fn t5_config(dir: &Path) -> Result<T5Config> {
    let d = Doc::load(&dir.join("config.json"))?;
    let t = T5Config {
        d_model: d.usize(&["d_model"])?,
        d_kv: d.usize(&["d_kv"])?,
        heads: d.usize(&["num_heads"])?,
        d_ff: d.usize(&["d_ff"])?,
        layers: d.usize(&["num_layers"])?,
        vocab: d.usize(&["vocab_size"])?,
        buckets: d.usize_or(&["relative_attention_num_buckets"], 32)?,
        max_distance: d.usize_or(&["relative_attention_max_distance"], 128)?,
        eps: d.f64_or(&["layer_norm_epsilon"], 1e-6)?,
        feed_forward_proj: d.str_or(&["feed_forward_proj"], "relu")?,
    };
    if t.feed_forward_proj != "relu" {
        return Err(Error::file(
            dir.join("config.json"),
            format!(
                "feed_forward_proj `{}` is not supported (t5-base uses relu)",
                t.feed_forward_proj
            ),
        ));
    }
    Ok(t)
}

fn tokenizer_config(y: &Doc, mae: MaeConfig, pre: Preprocess) -> Result<TokenizerConfig> {
    let mfv = vit_stack(y, &["m_former", "config"])?;
    check_heads("M-Former", &mfv)?;
    let m_former = MFormerConfig {
        vit: mfv,
        query_num: y.usize(&["m_former", "config", "query_num"])?,
        input_hidden: y.usize(&["m_former", "config", "input_hidden_size"])?,
        num_patches: y.usize(&["m_former", "config", "num_patches"])?,
    };
    let dv = vit_stack(y, &["decoder", "config"])?;
    check_heads("decoder", &dv)?;
    let dp = |k: &'static str| -> Vec<&str> { vec!["decoder", "config", k] };
    let decoder = DecoderConfig {
        vit: dv,
        query_num: y.usize(&dp("query_num"))?,
        image_size: y.usize(&dp("image_size"))?,
        patch_size: y.usize(&dp("patch_size"))?,
        channels: y.usize_or(&dp("num_channels"), 3)?,
        encoder_stride: y.usize(&dp("encoder_stride"))?,
        num_patches: y.usize(&dp("num_patches"))?,
    };
    let fusion = y.str_or(&dp("query_fusion_mode"), "add")?;
    if fusion != "add" {
        return Err(Error::file(
            &y.path,
            format!("decoder.config.query_fusion_mode = `{fusion}` is not supported (only `add`)"),
        ));
    }
    if y.bool_or(&dp("use_mask_token"), false)?
        || y.bool_or(&dp("is_io_hidden_states"), false)?
        || y.has(&["hidden_state_decoder"])
    {
        return Err(Error::file(
            &y.path,
            "decoder variants with mask tokens / hidden-state decoders are not supported",
        ));
    }
    let codebook_size = y.usize(&["vector_quantizer", "n_e"])?;
    let codebook_dim = y.usize(&["vector_quantizer", "e_dim"])?;
    if y.usize_or(&["codebook_dim"], codebook_dim)? != codebook_dim {
        return Err(Error::file(
            &y.path,
            "codebook_dim differs from vector_quantizer.e_dim",
        ));
    }
    if codebook_size > 256 {
        return Err(Error::file(
            &y.path,
            format!("codebook of {codebook_size} codes: ids must fit in u8"),
        ));
    }
    if m_former.input_hidden != mae.vit.hidden || m_former.num_patches != mae.num_patches() + 1 {
        return Err(Error::input(format!(
            "the MAE folder does not fit this tokenizer: M-Former expects {} tokens of width {}, the MAE gives {} of width {}",
            m_former.num_patches,
            m_former.input_hidden,
            mae.num_patches() + 1,
            mae.vit.hidden
        )));
    }
    let g = decoder.image_size / decoder.patch_size.max(1);
    if decoder.num_patches != g * g
        || decoder.encoder_stride != decoder.patch_size
        || decoder.image_size != mae.image_size
    {
        return Err(Error::file(&y.path, "decoder image_size / patch_size / num_patches / encoder_stride are inconsistent with each other or with the MAE"));
    }
    Ok(TokenizerConfig {
        mae,
        m_former,
        codebook_size,
        codebook_dim,
        decoder,
        preprocess: pre,
    })
}

fn gpt_config(y: &Doc, mae: MaeConfig, pre: Preprocess, t5: T5Config) -> Result<MotoGptConfig> {
    let g = |k: &'static str| -> Vec<&str> { vec!["model_causal_transformer", "config", k] };
    let n_embd = y.usize(&g("n_embd"))?;
    let gpt = Gpt2Config {
        n_embd,
        n_layer: y.usize(&g("n_layer"))?,
        n_head: y.usize(&g("n_head"))?,
        n_inner: y.usize_or(&g("n_inner"), 4 * n_embd)?,
        eps: y.f64_or(&g("layer_norm_epsilon"), 1e-5)?,
        act: y.str_or(&g("activation_function"), "gelu_new")?,
        n_positions: y.usize_or(&g("n_positions"), 1024)?,
    };
    if gpt.n_head == 0
        || n_embd % gpt.n_head != 0
        || !["relu", "gelu", "gelu_new"].contains(&gpt.act.as_str())
    {
        return Err(Error::file(
            &y.path,
            format!(
                "GPT: {n_embd} wide with {} heads and `{}` is not supported",
                gpt.n_head, gpt.act
            ),
        ));
    }
    for k in ["use_timestep_embedding", "use_latent_motion_pos_embedding"] {
        if y.bool_or(&[k], false)? {
            return Err(Error::file(
                &y.path,
                format!("`{k}: true` is not supported (no released model uses it)"),
            ));
        }
    }
    if !y.bool_or(&["model_vision", "use_obs_feature"], true)? {
        return Err(Error::file(
            &y.path,
            "model_vision.use_obs_feature: false is not supported",
        ));
    }
    let c = MotoGptConfig {
        gpt,
        hidden_size: y.usize(&["hidden_size"])?,
        act_dim: y.usize(&["act_dim"])?,
        sequence_length: y.usize(&["sequence_length"])?,
        chunk_size: y.usize(&["chunk_size"])?,
        per_latent_motion_len: y.usize(&["per_latent_motion_len"])?,
        codebook_size: y.usize(&["latent_motion_codebook_size"])?,
        latent_motion_pred: y.bool_or(&["latent_motion_pred"], true)?,
        act_pred: y.bool_or(&["act_pred"], false)?,
        img_feat_dim: y.usize(&["img_feat_dim"])?,
        patch_feat_dim: y.usize(&["patch_feat_dim"])?,
        lang_feat_dim: y.usize(&["lang_feat_dim"])?,
        mask_latent_motion_probability: y.f64_or(&["mask_latent_motion_probability"], 0.0)?,
        pred_discrete_arm_action: y.bool_or(&["pred_discrete_arm_action"], false)?,
        mae,
        t5,
        preprocess: pre,
    };
    if c.hidden_size != c.gpt.n_embd
        || c.img_feat_dim != c.mae.vit.hidden
        || c.patch_feat_dim != c.mae.vit.hidden
        || c.lang_feat_dim != c.t5.d_model
    {
        return Err(Error::input(format!(
            "the encoders do not fit this Moto-GPT: it expects image features of {} / {}, text features of {}, got MAE {} and T5 {}",
            c.img_feat_dim, c.patch_feat_dim, c.lang_feat_dim, c.mae.vit.hidden, c.t5.d_model
        )));
    }
    if c.act_dim < 2 || c.codebook_size > 256 {
        return Err(Error::file(
            &y.path,
            "act_dim must be ≥ 2 and the codebook ≤ 256 codes",
        ));
    }
    Ok(c)
}

/// The fixed 2-D sin-cos table of ViTMAE (CLS row zero), computed in f64 and cast to f32.
pub fn mae_sincos(width: usize, grid: usize) -> Vec<f32> {
    let quarter = width / 4;
    let mut out = vec![0f32; (grid * grid + 1) * width];
    for p in 0..grid * grid {
        let (row, col) = ((p / grid) as f64, (p % grid) as f64);
        let at = &mut out[(p + 1) * width..(p + 2) * width];
        for (half, pos) in [(0, col), (1, row)] {
            for k in 0..quarter {
                let omega = 1.0 / 10000f64.powf(k as f64 / quarter as f64);
                at[half * 2 * quarter + k] = (pos * omega).sin() as f32;
                at[half * 2 * quarter + quarter + k] = (pos * omega).cos() as f32;
            }
        }
    }
    out
}

fn find_weights(dir: &Path) -> Result<PathBuf> {
    for name in ["model.safetensors", "pytorch_model.bin"] {
        let p = dir.join(name);
        if p.exists() {
            return Ok(p);
        }
    }
    Err(Error::file(
        dir,
        "no model.safetensors or pytorch_model.bin in this folder",
    ))
}

/// The MAE encoder tensors (the `vit.` part of ViTMAEForPreTraining), under `prefix`.
fn mae_tensors(dir: &Path, cfg: &MaeConfig, prefix: &str, into: &mut TensorMap) -> Result<()> {
    let all = read_weights(&find_weights(dir)?)?;
    let has_vit = all.keys().any(|k| k.starts_with("vit."));
    for (k, t) in all {
        let key = if has_vit {
            match k.strip_prefix("vit.") {
                Some(s) => s.to_string(),
                None => continue, // the MAE pre-training decoder
            }
        } else if k.starts_with("decoder.") {
            continue;
        } else {
            k
        };
        into.insert(format!("{prefix}{key}"), t);
    }
    let pos = format!("{prefix}embeddings.position_embeddings");
    into.entry(pos).or_insert_with(|| {
        let g = cfg.image_size / cfg.patch_size;
        HostTensor::from_f32(
            &[1, g * g + 1, cfg.vit.hidden],
            &mae_sincos(cfg.vit.hidden, g),
        )
    });
    Ok(())
}

/// The T5 encoder tensors (`shared.weight`, `encoder.*`), under `prefix`.
fn t5_tensors(dir: &Path, prefix: &str, into: &mut TensorMap) -> Result<()> {
    let mut all = read_weights(&find_weights(dir)?)?;
    let tied = all.remove("encoder.embed_tokens.weight");
    match (all.remove("shared.weight"), tied) {
        (Some(s), _) | (None, Some(s)) => {
            into.insert(format!("{prefix}shared.weight"), s);
        }
        (None, None) => {
            return Err(Error::file(
                dir,
                "T5 weights have neither shared.weight nor encoder.embed_tokens.weight",
            ))
        }
    }
    for (k, t) in all {
        if k.starts_with("encoder.") {
            into.insert(format!("{prefix}{k}"), t);
        }
    }
    Ok(())
}

fn is_lower_triangular_ones(t: &HostTensor) -> bool {
    let n = match t.shape.as_slice() {
        [1, 1, a, b] if a == b => *a,
        _ => return false,
    };
    t.dtype == HostDType::U8
        && t.data
            .iter()
            .enumerate()
            .all(|(i, &v)| v == ((i % n) <= (i / n)) as u8)
}

/// Casts floating tensors to the stored dtype; anything else is a wrong-dtype error.
fn cast(name: &str, t: HostTensor, dtype: StoreDType) -> Result<HostTensor> {
    let v = t.to_f32().map_err(|_| {
        Error::input(format!(
            "`{name}` has dtype {:?}, expected floating point",
            t.dtype
        ))
    })?;
    Ok(match dtype {
        StoreDType::F32 if t.dtype == HostDType::F32 => t,
        StoreDType::F32 => HostTensor::from_f32(&t.shape, &v),
        StoreDType::F16 => {
            let h: Vec<half::f16> = v.iter().map(|&x| half::f16::from_f32(x)).collect();
            HostTensor {
                dtype: HostDType::F16,
                shape: t.shape,
                data: bytemuck::cast_slice(&h).to_vec(),
            }
        }
    })
}

/// The model kind named by `_target_` of an official `config.yaml`.
pub fn official_kind(y: &Doc) -> Result<&'static str> {
    let target = y.str(&["_target_"])?;
    if target.ends_with("LatentMotionTokenizer") {
        Ok("latent_motion_tokenizer")
    } else if target.ends_with("MotoGPT") {
        Ok("moto_gpt")
    } else {
        Err(Error::file(&y.path, format!("unknown model kind `{target}` (expected a LatentMotionTokenizer or MotoGPT config)")))
    }
}

/// Builds the config and tensors of a conversion without writing anything.
pub fn build(opts: &ConvertOptions) -> Result<(Converted, TensorMap, Vec<String>)> {
    let y = Doc::load(&opts.official.join("config.yaml"))?;
    let kind = official_kind(&y)?;
    if !opts.mae.is_dir() {
        return Err(Error::file(&opts.mae, "MAE folder not found (the HF `facebook/vit-mae-large` folder: config.json, preprocessor_config.json, pytorch_model.bin)"));
    }
    let (mae, pre) = mae_config(&opts.mae)?;
    let official = read_weights(&opts.official.join("pytorch_model.bin"))?;
    let mut tensors = TensorMap::new();
    let mut dropped = Vec::new();
    let (model, mae_prefix, t5_prefix) = if kind == "latent_motion_tokenizer" {
        let c = tokenizer_config(&y, mae.clone(), pre)?;
        mae_tensors(&opts.mae, &mae, MAE_PREFIX_TOKENIZER, &mut tensors)?;
        (Model::LatentMotionTokenizer(c), MAE_PREFIX_TOKENIZER, None)
    } else {
        let t5_dir = opts.t5.as_ref().ok_or_else(|| {
            Error::input("a Moto-GPT conversion needs --t5 (the HF `t5-base` folder)")
        })?;
        if !t5_dir.is_dir() {
            return Err(Error::file(t5_dir, "T5 folder not found (the HF `t5-base` folder: config.json, model.safetensors, tokenizer.json)"));
        }
        if !t5_dir.join("tokenizer.json").exists() {
            return Err(Error::file(
                t5_dir,
                "tokenizer.json is missing from the T5 folder",
            ));
        }
        let c = gpt_config(&y, mae.clone(), pre, t5_config(t5_dir)?)?;
        mae_tensors(&opts.mae, &mae, MAE_PREFIX_GPT, &mut tensors)?;
        t5_tensors(t5_dir, T5_PREFIX, &mut tensors)?;
        (
            Model::MotoGpt(c),
            MAE_PREFIX_GPT,
            Some(T5_PREFIX.to_string()),
        )
    };
    for (k, t) in official {
        if is_causal_buffer(&k) {
            if !is_lower_triangular_ones(&t) {
                return Err(Error::input(format!(
                    "`{k}` is not the lower-triangular causal mask the GPT expects"
                )));
            }
            dropped.push(k);
            continue;
        }
        if tensors.insert(k.clone(), t).is_some() {
            return Err(Error::input(format!(
                "`{k}` appears both in the checkpoint and an encoder folder"
            )));
        }
    }
    let conv = Converted {
        format_version: FORMAT_VERSION,
        dtype: match opts.dtype {
            StoreDType::F32 => "f32".into(),
            StoreDType::F16 => "f16".into(),
        },
        model,
        sources: Sources {
            official: opts.official.display().to_string(),
            mae: opts.mae.display().to_string(),
            t5: opts.t5.as_ref().map(|p| p.display().to_string()),
        },
        mae_prefix: mae_prefix.to_string(),
        t5_prefix,
    };
    keys::check(
        &format!("converting {}", opts.official.display()),
        &keys::expected(&conv),
        &tensors,
    )?;
    let tensors = tensors
        .into_iter()
        .map(|(k, t)| cast(&k, t, opts.dtype).map(|t| (k, t)))
        .collect::<Result<TensorMap>>()?;
    Ok((conv, tensors, dropped))
}

/// Converts and writes the output folder atomically.
pub fn convert(opts: &ConvertOptions) -> Result<Report> {
    if opts.out.exists() && !opts.force {
        return Err(Error::file(
            &opts.out,
            "output folder already exists (use --force to replace it)",
        ));
    }
    let (conv, tensors, dropped) = build(opts)?;
    let parent = opts
        .out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::Io {
        path: parent.into(),
        source: e,
    })?;
    let name = opts
        .out
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "model".into());
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    let result = (|| -> Result<()> {
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir(&tmp).map_err(|e| Error::Io {
            path: tmp.clone(),
            source: e,
        })?;
        let json = serde_json::to_string_pretty(&conv).map_err(|e| Error::input(e.to_string()))?;
        std::fs::write(tmp.join("config.json"), json).map_err(|e| Error::Io {
            path: tmp.join("config.json"),
            source: e,
        })?;
        let meta = [("format".to_string(), "moto".to_string())]
            .into_iter()
            .collect();
        write_safetensors(&tmp.join("model.safetensors"), &tensors, Some(meta))?;
        if let Some(t5) = &opts.t5 {
            if matches!(conv.model, Model::MotoGpt(_)) {
                std::fs::copy(t5.join("tokenizer.json"), tmp.join("tokenizer.json")).map_err(
                    |e| Error::Io {
                        path: t5.join("tokenizer.json"),
                        source: e,
                    },
                )?;
            }
        }
        if opts.out.exists() {
            let old = parent.join(format!(".{name}.old-{}", std::process::id()));
            std::fs::rename(&opts.out, &old).map_err(|e| Error::Io {
                path: opts.out.clone(),
                source: e,
            })?;
            std::fs::rename(&tmp, &opts.out).map_err(|e| Error::Io {
                path: opts.out.clone(),
                source: e,
            })?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&tmp, &opts.out).map_err(|e| Error::Io {
                path: opts.out.clone(),
                source: e,
            })?;
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result?;
    Ok(Report {
        kind: conv.model.kind(),
        tensors: tensors.len(),
        params: tensors.values().map(|t| t.numel()).sum(),
        dropped,
    })
}
