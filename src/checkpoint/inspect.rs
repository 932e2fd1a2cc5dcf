//! `moto inspect DIR`: kind, sizes, parameters per component, dtype and bytes, for converted
//! folders, official Moto folders and HF encoder folders.

use super::yaml::Doc;
use super::{read_weights, TensorMap};
use crate::config::Converted;
use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::fmt::Write;
use std::path::Path;

/// Component of a key: its encoder prefix or first path element.
fn component(key: &str) -> String {
    for p in ["image_encoder.", "model_vision.", "model_lang."] {
        if key.starts_with(p) {
            return p.trim_end_matches('.').to_string();
        }
    }
    key.split('.').next().unwrap_or(key).to_string()
}

fn table(tensors: &TensorMap) -> String {
    let mut by: BTreeMap<String, (usize, usize, usize, String)> = BTreeMap::new();
    for (k, t) in tensors {
        let e = by.entry(component(k)).or_insert((0, 0, 0, String::new()));
        e.0 += 1;
        e.1 += t.numel();
        e.2 += t.data.len();
        let d = format!("{:?}", t.dtype);
        if !e.3.split('+').any(|x| x == d) {
            e.3 = if e.3.is_empty() {
                d
            } else {
                format!("{}+{d}", e.3)
            };
        }
    }
    let mut s = format!(
        "{:<28} {:>8} {:>14} {:>14}  dtype\n",
        "component", "tensors", "parameters", "bytes"
    );
    let (mut n, mut p, mut b) = (0, 0, 0);
    for (c, (tn, tp, tb, d)) in &by {
        let _ = writeln!(s, "{c:<28} {tn:>8} {tp:>14} {tb:>14}  {d}");
        n += tn;
        p += tp;
        b += tb;
    }
    let _ = writeln!(s, "{:<28} {n:>8} {p:>14} {b:>14}", "total");
    s
}

/// A report on the folder, as printed by `moto inspect`.
pub fn inspect(dir: &Path) -> Result<String> {
    let mut s = String::new();
    let cfg_json = dir.join("config.json");
    if super::convert::is_converted_folder(dir) {
        let c = Converted::load(dir)?;
        let _ = writeln!(
            s,
            "{}: converted moto model, kind {}, weights stored as {}",
            dir.display(),
            c.model.kind(),
            c.dtype
        );
        let _ = writeln!(
            s,
            "sizes: {}",
            serde_json::to_string_pretty(&c.model).unwrap_or_default()
        );
        let _ = writeln!(
            s,
            "sources: {}",
            serde_json::to_string(&c.sources).unwrap_or_default()
        );
        s.push_str(&table(&super::read_safetensors(
            &dir.join("model.safetensors"),
        )?));
        return Ok(s);
    }
    if dir.join("config.yaml").exists() {
        let y = Doc::load(&dir.join("config.yaml"))?;
        let kind = super::convert::official_kind(&y)?;
        let _ = writeln!(
            s,
            "{}: official Moto checkpoint, kind {kind} ({})",
            dir.display(),
            y.str(&["_target_"])?
        );
        if kind == "moto_gpt" {
            let _ = writeln!(
                s,
                "act_pred {}, hidden {}, layers {}, heads {}, chunk {}, sequence {}",
                y.bool_or(&["act_pred"], false)?,
                y.usize(&["hidden_size"])?,
                y.usize(&["model_causal_transformer", "config", "n_layer"])?,
                y.usize(&["model_causal_transformer", "config", "n_head"])?,
                y.usize(&["chunk_size"])?,
                y.usize(&["sequence_length"])?
            );
        } else {
            let _ = writeln!(
                s,
                "M-Former {} wide x {} layers, codebook {} x {}, decoder {} wide x {} layers, image {}",
                y.usize(&["m_former", "config", "hidden_size"])?,
                y.usize(&["m_former", "config", "num_hidden_layers"])?,
                y.usize(&["vector_quantizer", "n_e"])?,
                y.usize(&["vector_quantizer", "e_dim"])?,
                y.usize(&["decoder", "config", "hidden_size"])?,
                y.usize(&["decoder", "config", "num_hidden_layers"])?,
                y.usize(&["decoder", "config", "image_size"])?
            );
        }
        s.push_str(&table(&read_weights(&dir.join("pytorch_model.bin"))?));
        return Ok(s);
    }
    if cfg_json.exists() {
        let d = Doc::load(&cfg_json)?;
        let _ = writeln!(
            s,
            "{}: Hugging Face folder, model_type {}",
            dir.display(),
            d.str_or(&["model_type"], "?")?
        );
        for name in ["model.safetensors", "pytorch_model.bin"] {
            let p = dir.join(name);
            if p.exists() {
                let _ = writeln!(s, "weights: {name}");
                s.push_str(&table(&read_weights(&p)?));
                return Ok(s);
            }
        }
        return Ok(s);
    }
    Err(Error::file(
        dir,
        "not a model folder (no config.json or config.yaml)",
    ))
}

/// Each checksummed file of a converted folder against what its config.json records: a line
/// per file, and an error naming every file that does not match.
pub fn verify(dir: &Path) -> Result<String> {
    let conv = Converted::load(dir)?;
    let mut s = String::new();
    let mut bad = Vec::new();
    for name in conv.checksummed_files() {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(|e| Error::Io {
            path: path.clone(),
            source: e,
        })?;
        let status = match super::verify(&conv, name, &bytes) {
            Some(true) => "ok",
            Some(false) => {
                bad.push(name.to_string());
                "DOES NOT MATCH its recorded checksum"
            }
            None => "unverified (no checksum recorded: converted before format 2)",
        };
        let _ = writeln!(s, "verify {name}: {status}");
    }
    if bad.is_empty() {
        Ok(s)
    } else {
        print!("{s}");
        Err(Error::file(dir, format!("not as converted: {} differ(s) from the checksums in config.json (corrupt, or changed after conversion); convert again", bad.join(", "))))
    }
}
