//! `moto convert`: an official Moto checkpoint folder + the HF MAE (and T5) folders → one
//! converted folder (`config.json`, `model.safetensors`, `tokenizer.json` for GPTs).
//! Keys keep their official names; the frozen encoders go under `mae_prefix` / `t5_prefix`.
//! Output is written under a temporary name and renamed at the end, so a failed conversion
//! never leaves a half-written model behind.

use super::keys::{self, is_causal_buffer};
use super::yaml::Doc;
use super::{read_weights, HostDType, HostTensor, TensorMap};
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

/// The MAE encoder config from an HF `facebook/vit-mae-large`-style folder.
pub fn mae_config(dir: &Path) -> Result<(MaeConfig, Preprocess)> {
    let cfg = Doc::load(&dir.join("config.json"))?;
    let vit = vit_stack(&cfg, &[])?;
    let mae = MaeConfig {
        vit,
        image_size: cfg.usize(&["image_size"])?,
        patch_size: cfg.usize(&["patch_size"])?,
        channels: cfg.usize_or(&["num_channels"], 3)?,
    };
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
    let m_former = MFormerConfig {
        vit: mfv,
        query_num: y.usize(&["m_former", "config", "query_num"])?,
        input_hidden: y.usize(&["m_former", "config", "input_hidden_size"])?,
        num_patches: y.usize(&["m_former", "config", "num_patches"])?,
    };
    let dv = vit_stack(y, &["decoder", "config"])?;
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

/// Builds the config and tensors of a conversion without writing anything. The config is
/// validated before any tensor is read or built from it.
pub fn build(opts: &ConvertOptions) -> Result<(Converted, TensorMap, Vec<String>)> {
    let y = Doc::load(&opts.official.join("config.yaml"))?;
    let kind = official_kind(&y)?;
    if !opts.mae.is_dir() {
        return Err(Error::file(&opts.mae, "MAE folder not found (the HF `facebook/vit-mae-large` folder: config.json, preprocessor_config.json, pytorch_model.bin)"));
    }
    let (mae, pre) = mae_config(&opts.mae)?;
    let (model, mae_prefix, t5_dir) = if kind == "latent_motion_tokenizer" {
        (
            Model::LatentMotionTokenizer(tokenizer_config(&y, mae.clone(), pre)?),
            MAE_PREFIX_TOKENIZER,
            None,
        )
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
        (
            Model::MotoGpt(gpt_config(&y, mae.clone(), pre, t5_config(t5_dir)?)?),
            MAE_PREFIX_GPT,
            Some(t5_dir),
        )
    };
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
        t5_prefix: t5_dir.map(|_| T5_PREFIX.to_string()),
        checksums: Default::default(),
    };
    conv.validate(&opts.official.join("config.yaml"))?;
    let mut tensors = TensorMap::new();
    mae_tensors(&opts.mae, &mae, mae_prefix, &mut tensors)?;
    if let Some(t5_dir) = t5_dir {
        t5_tensors(t5_dir, T5_PREFIX, &mut tensors)?;
    }
    let mut dropped = Vec::new();
    for (k, t) in read_weights(&opts.official.join("pytorch_model.bin"))? {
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

/// A path with symbolic links and `..` resolved, also where its last parts do not exist yet
/// (those are taken as written: they cannot be links).
fn resolved(p: &Path) -> Result<PathBuf> {
    use std::path::Component;
    let abs = if p.is_absolute() {
        p.to_path_buf()
    } else {
        std::env::current_dir()
            .map_err(|e| Error::Io {
                path: p.into(),
                source: e,
            })?
            .join(p)
    };
    let parts: Vec<Component> = abs.components().collect();
    for i in (1..=parts.len()).rev() {
        if let Ok(mut c) = parts[..i].iter().collect::<PathBuf>().canonicalize() {
            for part in &parts[i..] {
                match part {
                    Component::ParentDir => {
                        c.pop();
                    }
                    Component::CurDir => {}
                    other => c.push(other),
                }
            }
            return Ok(c);
        }
    }
    Ok(abs)
}

/// Refuses an output folder that is, contains or lies inside an input: replacing it would
/// delete the inputs.
fn check_output_apart(opts: &ConvertOptions) -> Result<()> {
    let out = resolved(&opts.out)?;
    let inputs = [
        Some(("--official", &opts.official)),
        Some(("--mae", &opts.mae)),
        opts.t5.as_ref().map(|t| ("--t5", t)),
    ];
    for (flag, input) in inputs.into_iter().flatten() {
        let inp = resolved(input)?;
        if out.starts_with(&inp) || inp.starts_with(&out) {
            return Err(Error::file(&opts.out, format!("the output folder overlaps the {flag} input {}: choose an output outside every input", input.display())));
        }
    }
    Ok(())
}

/// Whether `dir` holds a converted model (its config.json says so), the only kind of folder
/// `--force` replaces.
pub fn is_converted_folder(dir: &Path) -> bool {
    let Ok(text) = std::fs::read_to_string(dir.join("config.json")) else {
        return false;
    };
    serde_json::from_str::<serde_json::Value>(&text).is_ok_and(|v| {
        v.get("format_version").is_some() && v.get("model").and_then(|m| m.get("kind")).is_some()
    })
}

/// Converts and writes the output folder atomically: written under a temporary name beside
/// it, checksums recorded in its config.json, then renamed into place.
pub fn convert(opts: &ConvertOptions) -> Result<Report> {
    check_output_apart(opts)?;
    if opts.out.exists() || opts.out.is_symlink() {
        if !opts.force {
            return Err(Error::file(
                &opts.out,
                "output folder already exists (use --force to replace it)",
            ));
        }
        if opts.out.is_symlink() || !opts.out.is_dir() || !is_converted_folder(&opts.out) {
            return Err(Error::file(&opts.out, "exists and is not a converted moto model folder: --force replaces only those; choose another output"));
        }
    }
    let (mut conv, tensors, dropped) = build(opts)?;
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
        let write = |file: &str, bytes: &[u8]| {
            std::fs::write(tmp.join(file), bytes).map_err(|e| Error::Io {
                path: opts.out.join(file),
                source: e,
            })
        };
        let meta = [("format".to_string(), "moto".to_string())]
            .into_iter()
            .collect();
        let weights = super::serialize_safetensors(&tensors, Some(meta))
            .map_err(|e| Error::file(opts.out.join("model.safetensors"), e))?;
        conv.checksums
            .insert("model.safetensors".into(), super::checksum(&weights));
        write("model.safetensors", &weights)?;
        drop(weights);
        if let (Some(t5), Model::MotoGpt(_)) = (&opts.t5, &conv.model) {
            let text = std::fs::read(t5.join("tokenizer.json")).map_err(|e| Error::Io {
                path: t5.join("tokenizer.json"),
                source: e,
            })?;
            conv.checksums
                .insert("tokenizer.json".into(), super::checksum(&text));
            write("tokenizer.json", &text)?;
        }
        let json = serde_json::to_string_pretty(&conv).map_err(|e| Error::input(e.to_string()))?;
        write("config.json", json.as_bytes())?;
        if opts.out.exists() {
            let old = parent.join(format!(".{name}.old-{}", std::process::id()));
            std::fs::rename(&opts.out, &old).map_err(|e| Error::Io {
                path: opts.out.clone(),
                source: e,
            })?;
            if let Err(e) = std::fs::rename(&tmp, &opts.out) {
                let _ = std::fs::rename(&old, &opts.out);
                return Err(Error::Io {
                    path: opts.out.clone(),
                    source: e,
                });
            }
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
