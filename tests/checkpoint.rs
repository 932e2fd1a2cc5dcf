//! Converter and loaders: every fixture converts bit for bit; every kind of bad input gives a
//! clear error, no panic and no partial output.

mod common;
use common::fixtures;
use moto::checkpoint::convert::{convert, mae_sincos, ConvertOptions, StoreDType};
use moto::checkpoint::{
    self, keys, parse_safetensors, pickle, torch, HostDType, HostTensor, TensorMap,
};

use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

const MODELS: [&str; 4] = [
    "latent_motion_tokenizer",
    "moto_gpt_pretrained",
    "moto_gpt_finetuned_rt1",
    "moto_gpt_finetuned_calvin",
];

fn official(name: &str) -> PathBuf {
    fixtures().join("official").join(name)
}

fn opts(model: &str, out: &Path) -> ConvertOptions {
    ConvertOptions {
        official: official(model),
        mae: official("vit-mae"),
        t5: Some(official("t5")),
        out: out.into(),
        dtype: StoreDType::F32,
        force: false,
    }
}

fn st(path: &Path) -> TensorMap {
    checkpoint::read_safetensors(path).unwrap()
}

#[test]
fn every_fixture_converts_bit_for_bit() {
    let tmp = tempfile::tempdir().unwrap();
    let mae_ref = st(&fixtures().join("official-tensors/vit-mae.safetensors"));
    let t5_ref = st(&official("t5").join("model.safetensors"));
    for model in MODELS {
        let out = tmp.path().join(model);
        let report = convert(&opts(model, &out)).unwrap();
        let got = st(&out.join("model.safetensors"));
        let reference = st(&fixtures().join(format!("official-tensors/{model}.safetensors")));
        let gpt = model.starts_with("moto_gpt");
        let mae_prefix = if gpt {
            "model_vision."
        } else {
            "image_encoder."
        };
        let mut expected_keys = 0;
        for (k, t) in &reference {
            if keys::is_causal_buffer(k) {
                assert!(!got.contains_key(k));
                continue;
            }
            expected_keys += 1;
            assert_eq!(
                got.get(k),
                Some(t),
                "{model}: `{k}` differs from the official tensor"
            );
        }
        for (k, t) in &mae_ref {
            if let Some(enc) = k.strip_prefix("vit.") {
                expected_keys += 1;
                assert_eq!(
                    got.get(&format!("{mae_prefix}{enc}")),
                    Some(t),
                    "{model}: MAE `{k}`"
                );
            }
        }
        if gpt {
            for (k, t) in &t5_ref {
                if k == "shared.weight" || k.starts_with("encoder.") {
                    expected_keys += 1;
                    assert_eq!(
                        got.get(&format!("model_lang.{k}")),
                        Some(t),
                        "{model}: T5 `{k}`"
                    );
                }
            }
            assert_eq!(report.dropped.len(), 3);
            assert!(out.join("tokenizer.json").exists());
        }
        assert_eq!(
            got.len(),
            expected_keys,
            "{model}: unexpected extra tensors"
        );
        // The converted folder loads with its key check, and its config says where parts came from.
        let (conv, loaded) = checkpoint::load_converted(&out).unwrap();
        assert_eq!(loaded.len(), got.len());
        assert!(conv.sources.official.ends_with(model));
    }
}

#[test]
fn regenerated_mae_position_table_equals_the_stored_one() {
    let mae = st(&fixtures().join("official-tensors/vit-mae.safetensors"));
    let stored = mae["vit.embeddings.position_embeddings"].to_f32().unwrap();
    let (cfg, _) = moto::checkpoint::convert::mae_config(&official("vit-mae")).unwrap();
    let regen = mae_sincos(cfg.vit.hidden, cfg.image_size / cfg.patch_size);
    assert_eq!(regen.len(), stored.len());
    assert!(
        regen
            .iter()
            .zip(&stored)
            .all(|(a, b)| a.to_bits() == b.to_bits()),
        "sin-cos table differs"
    );
}

#[test]
fn f16_folders_store_half_and_load_as_f32() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("lmt16");
    convert(&ConvertOptions {
        dtype: StoreDType::F16,
        ..opts("latent_motion_tokenizer", &out)
    })
    .unwrap();
    let raw = st(&out.join("model.safetensors"));
    assert!(raw.values().all(|t| t.dtype == HostDType::F16));
    let reference = st(&fixtures().join("official-tensors/latent_motion_tokenizer.safetensors"));
    let (_, loaded) = checkpoint::load_converted(&out).unwrap();
    let k = "vector_quantizer.embedding.weight";
    let want: Vec<f32> = reference[k]
        .to_f32()
        .unwrap()
        .iter()
        .map(|&v| half::f16::from_f32(v).to_f32())
        .collect();
    assert_eq!(loaded[k].to_f32().unwrap(), want);
    assert_eq!(loaded[k].dtype, HostDType::F32);
}

fn zip_entries(path: &Path) -> Vec<(String, Vec<u8>)> {
    let f = std::fs::File::open(path).unwrap();
    let mut z = zip::ZipArchive::new(f).unwrap();
    (0..z.len())
        .map(|i| {
            let mut e = z.by_index(i).unwrap();
            let mut v = Vec::new();
            e.read_to_end(&mut v).unwrap();
            (e.name().unwrap().to_string(), v)
        })
        .collect()
}

fn write_zip(path: &Path, entries: &[(String, Vec<u8>)]) {
    let mut w = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let o =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (n, d) in entries {
        w.start_file(n.as_str(), o).unwrap();
        w.write_all(d).unwrap();
    }
    w.finish().unwrap();
}

/// A copy of an official folder whose `pytorch_model.bin` went through `edit`.
fn edited_official(
    tmp: &Path,
    model: &str,
    edit: impl FnOnce(&mut Vec<(String, Vec<u8>)>),
) -> PathBuf {
    let dir = tmp.join(format!("{model}-edited"));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(official(model).join("config.yaml"), dir.join("config.yaml")).unwrap();
    let mut entries = zip_entries(&official(model).join("pytorch_model.bin"));
    edit(&mut entries);
    write_zip(&dir.join("pytorch_model.bin"), &entries);
    dir
}

fn replace(hay: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
    let pos = hay
        .windows(from.len())
        .position(|w| w == from)
        .expect("pattern present");
    [&hay[..pos], to, &hay[pos + from.len()..]].concat()
}

fn convert_err(o: &ConvertOptions) -> String {
    let e = convert(o).unwrap_err();
    assert!(
        !o.out.exists(),
        "a failed conversion left {}",
        o.out.display()
    );
    if let Some(parent) = o.out.parent() {
        for entry in std::fs::read_dir(parent).unwrap() {
            let n = entry.unwrap().file_name().to_string_lossy().to_string();
            assert!(!n.contains(".partial-"), "partial output {n} left behind");
        }
    }
    e.to_string()
}

fn expect(msg: &str, needle: &str) {
    assert!(
        msg.contains(needle),
        "error `{msg}` should mention `{needle}`"
    );
}

#[test]
fn corrupt_checkpoints_give_clear_errors_and_no_output() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let model = "latent_motion_tokenizer";
    let bin = std::fs::read(official(model).join("pytorch_model.bin")).unwrap();

    // Truncated file.
    let d = tmp.path().join("trunc");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::copy(official(model).join("config.yaml"), d.join("config.yaml")).unwrap();
    std::fs::write(d.join("pytorch_model.bin"), &bin[..bin.len() / 2]).unwrap();
    expect(
        &convert_err(&ConvertOptions {
            official: d.clone(),
            ..opts(model, &out)
        }),
        "pytorch_model.bin",
    );
    // Not a zip at all / legacy pickle.
    std::fs::write(d.join("pytorch_model.bin"), b"hello").unwrap();
    expect(
        &convert_err(&ConvertOptions {
            official: d.clone(),
            ..opts(model, &out)
        }),
        "not a torch zip checkpoint",
    );
    std::fs::write(d.join("pytorch_model.bin"), b"\x80\x02}q\x00.").unwrap();
    expect(
        &convert_err(&ConvertOptions {
            official: d.clone(),
            ..opts(model, &out)
        }),
        "legacy",
    );

    // A pickle calling a global outside the allow-list.
    let dir = edited_official(tmp.path(), model, |e| {
        let pkl = e.iter_mut().find(|(n, _)| n.ends_with("data.pkl")).unwrap();
        pkl.1 = replace(&pkl.1, b"collections\nOrderedDict\n", b"os\nsystem\n");
    });
    expect(
        &convert_err(&ConvertOptions {
            official: dir,
            ..opts(model, &out)
        }),
        "os.system is not allowed",
    );

    // An opcode outside the subset (INST) in place of a GLOBAL.
    let dir = edited_official(tmp.path(), model, |e| {
        let pkl = e.iter_mut().find(|(n, _)| n.ends_with("data.pkl")).unwrap();
        pkl.1 = replace(&pkl.1, b"ctorch\nFloatStorage\n", b"itorch\nFloatStorage\n");
    });
    expect(
        &convert_err(&ConvertOptions {
            official: dir,
            ..opts(model, &out)
        }),
        "opcode 0x69",
    );

    // A storage entry missing from the archive.
    let dir = edited_official(tmp.path(), model, |e| {
        e.retain(|(n, _)| !n.ends_with("/data/3"))
    });
    expect(
        &convert_err(&ConvertOptions {
            official: dir,
            ..opts(model, &out)
        }),
        "data/3",
    );

    // A storage shorter than its tensor.
    let dir = edited_official(tmp.path(), model, |e| {
        let s = e.iter_mut().find(|(n, _)| n.ends_with("/data/0")).unwrap();
        s.1.truncate(s.1.len() / 2);
    });
    expect(
        &convert_err(&ConvertOptions {
            official: dir,
            ..opts(model, &out)
        }),
        "bytes, expected",
    );
}

/// An MAE folder whose safetensors went through `edit`.
fn edited_mae(tmp: &Path, name: &str, edit: impl FnOnce(&mut TensorMap)) -> PathBuf {
    let dir = tmp.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    for f in ["config.json", "preprocessor_config.json"] {
        std::fs::copy(official("vit-mae").join(f), dir.join(f)).unwrap();
    }
    let mut t = st(&fixtures().join("official-tensors/vit-mae.safetensors"));
    edit(&mut t);
    checkpoint::write_safetensors(&dir.join("model.safetensors"), &t, None).unwrap();
    dir
}

#[test]
fn missing_extra_misshapen_and_mistyped_keys_are_all_listed() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let model = "latent_motion_tokenizer";
    let mae = edited_mae(tmp.path(), "mae-bad", |t| {
        t.remove("vit.layernorm.bias");
        t.insert(
            "vit.extra.weight".into(),
            HostTensor::from_f32(&[2], &[1.0, 2.0]),
        );
        let w = t.get_mut("vit.layernorm.weight").unwrap();
        w.shape = vec![w.numel() / 2, 2];
    });
    let msg = convert_err(&ConvertOptions {
        mae,
        ..opts(model, &out)
    });
    expect(&msg, "3 key problem(s)");
    expect(&msg, "missing `image_encoder.layernorm.bias`");
    expect(&msg, "unexpected `image_encoder.extra.weight`");
    expect(&msg, "`image_encoder.layernorm.weight` has shape");

    let mae = edited_mae(tmp.path(), "mae-int", |t| {
        let w = t.get_mut("vit.layernorm.weight").unwrap();
        let n = w.numel();
        *w = HostTensor {
            dtype: HostDType::I64,
            shape: w.shape.clone(),
            data: vec![0; n * 8],
        };
    });
    let msg = convert_err(&ConvertOptions {
        mae,
        ..opts(model, &out)
    });
    expect(&msg, "has dtype I64, expected floating point");

    // A converted folder whose safetensors lost a key is refused at load, before any GPU work.
    let good = tmp.path().join("good");
    convert(&opts(model, &good)).unwrap();
    let mut t = st(&good.join("model.safetensors"));
    t.remove("vq_up_resampler.0.bias");
    checkpoint::write_safetensors(&good.join("model.safetensors"), &t, None).unwrap();
    let e = checkpoint::load_converted(&good).unwrap_err().to_string();
    expect(&e, "missing `vq_up_resampler.0.bias`");
    // Truncated safetensors.
    let bytes = std::fs::read(good.join("model.safetensors")).unwrap();
    std::fs::write(good.join("model.safetensors"), &bytes[..bytes.len() - 100]).unwrap();
    expect(
        &checkpoint::load_converted(&good).unwrap_err().to_string(),
        "not a valid safetensors file",
    );
}

#[test]
fn config_and_folder_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let model = "moto_gpt_pretrained";
    // Unknown kind.
    let d = tmp.path().join("unknown");
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("config.yaml"), "_target_: some.other.Model\n").unwrap();
    std::fs::copy(
        official(model).join("pytorch_model.bin"),
        d.join("pytorch_model.bin"),
    )
    .unwrap();
    expect(
        &convert_err(&ConvertOptions {
            official: d,
            ..opts(model, &out)
        }),
        "unknown model kind `some.other.Model`",
    );
    // Missing encoders.
    expect(
        &convert_err(&ConvertOptions {
            mae: tmp.path().join("nope"),
            ..opts(model, &out)
        }),
        "MAE folder not found",
    );
    expect(
        &convert_err(&ConvertOptions {
            t5: None,
            ..opts(model, &out)
        }),
        "needs --t5",
    );
    expect(
        &convert_err(&ConvertOptions {
            t5: Some(tmp.path().join("nope")),
            ..opts(model, &out)
        }),
        "T5 folder not found",
    );
    // An encoder that does not fit the model (the T5 config of another width).
    let t5 = tmp.path().join("t5-wide");
    std::fs::create_dir_all(&t5).unwrap();
    for f in ["model.safetensors", "tokenizer.json"] {
        std::fs::copy(official("t5").join(f), t5.join(f)).unwrap();
    }
    let cfg = std::fs::read_to_string(official("t5").join("config.json"))
        .unwrap()
        .replace("\"d_model\": 56", "\"d_model\": 64");
    std::fs::write(t5.join("config.json"), cfg).unwrap();
    expect(
        &convert_err(&ConvertOptions {
            t5: Some(t5),
            ..opts(model, &out)
        }),
        "do not fit",
    );
    // An existing output folder is refused unless --force, and --force replaces it whole.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "old").unwrap();
    let e = convert(&opts(model, &out)).unwrap_err().to_string();
    expect(&e, "already exists");
    assert!(out.join("keep.txt").exists());
    convert(&ConvertOptions {
        force: true,
        ..opts(model, &out)
    })
    .unwrap();
    assert!(!out.join("keep.txt").exists() && out.join("model.safetensors").exists());
}

#[test]
fn mutated_checkpoints_never_panic() {
    // A small fuzz run in the test suite (the cargo-fuzz target in fuzz/ goes further).
    let bin = std::fs::read(official("moto_gpt_finetuned_rt1").join("pytorch_model.bin")).unwrap();
    let pkl = zip_entries(&official("moto_gpt_finetuned_rt1").join("pytorch_model.bin"))
        .into_iter()
        .find(|(n, _)| n.ends_with("data.pkl"))
        .unwrap()
        .1;
    let st_bytes = std::fs::read(official("t5").join("model.safetensors")).unwrap();
    let mut rng = SmallRng::seed_from_u64(5);
    for i in 0..600 {
        let mutate = |src: &[u8], rng: &mut SmallRng| {
            let mut v = src.to_vec();
            match rng.gen_range(0..3) {
                0 => v.truncate(rng.gen_range(0..v.len())),
                1 => {
                    for _ in 0..rng.gen_range(1..8) {
                        let p = rng.gen_range(0..v.len());
                        v[p] = rng.gen();
                    }
                }
                _ => {
                    let p = rng.gen_range(0..v.len());
                    v.insert(p, rng.gen());
                }
            }
            v
        };
        let _ = pickle::parse(&mutate(&pkl, &mut rng));
        if i % 6 == 0 {
            let _ = torch::parse_torch(&mutate(&bin, &mut rng));
            let _ = parse_safetensors(&mutate(&st_bytes, &mut rng));
        }
    }
    assert!(torch::parse_torch(b"PK\x03\x04").is_err());
}
