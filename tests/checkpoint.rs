//! Converter and loaders: every fixture converts bit for bit; every kind of bad input gives a
//! clear error, no panic and no partial output.

mod common;
use common::{fixtures, gpu};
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
    // (The edited file no longer matches its checksum; record the new one, as a folder made by
    // hand would, to reach the key check.)
    rehash(&good);
    let e = checkpoint::load_converted(&good).unwrap_err().to_string();
    expect(&e, "missing `vq_up_resampler.0.bias`");
    // Truncated safetensors.
    let bytes = std::fs::read(good.join("model.safetensors")).unwrap();
    std::fs::write(good.join("model.safetensors"), &bytes[..bytes.len() - 100]).unwrap();
    rehash(&good);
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
    // An existing output folder is refused unless --force, and --force replaces only a
    // converted model folder, whole.
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("keep.txt"), "old").unwrap();
    let e = convert(&opts(model, &out)).unwrap_err().to_string();
    expect(&e, "already exists");
    expect(
        &convert(&ConvertOptions {
            force: true,
            ..opts(model, &out)
        })
        .unwrap_err()
        .to_string(),
        "not a converted moto model folder",
    );
    assert_eq!(
        std::fs::read_to_string(out.join("keep.txt")).unwrap(),
        "old"
    );
    let conv = tmp.path().join("converted");
    convert(&opts(model, &conv)).unwrap();
    std::fs::write(conv.join("stray.txt"), "old").unwrap();
    convert(&ConvertOptions {
        force: true,
        ..opts(model, &conv)
    })
    .unwrap();
    assert!(!conv.join("stray.txt").exists() && conv.join("model.safetensors").exists());
}

/// Records the current checksums of a converted folder's files in its config.json.
fn rehash(dir: &Path) {
    let p = dir.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    for (name, sum) in v["checksums"].as_object_mut().unwrap() {
        *sum = checkpoint::checksum(&std::fs::read(dir.join(name)).unwrap()).into();
    }
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// Every file of the folders under `root`, with its bytes.
fn snapshot(root: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.clone(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
    }
}

#[test]
fn an_output_that_is_contains_or_lies_inside_an_input_is_refused_and_inputs_stay() {
    let tmp = tempfile::tempdir().unwrap();
    let inputs = tmp.path().join("in");
    let (ck, mae, t5) = (inputs.join("ck"), inputs.join("vit-mae"), inputs.join("t5"));
    copy_dir(&official("moto_gpt_pretrained"), &ck);
    copy_dir(&official("vit-mae"), &mae);
    copy_dir(&official("t5"), &t5);
    std::os::unix::fs::symlink(&ck, tmp.path().join("link-to-ck")).unwrap();
    let before = snapshot(&inputs);
    let o = |out: PathBuf| ConvertOptions {
        official: ck.clone(),
        mae: mae.clone(),
        t5: Some(t5.clone()),
        out,
        dtype: StoreDType::F32,
        force: true,
    };
    for out in [
        ck.clone(),
        mae.clone(),
        t5.clone(),
        inputs.clone(),
        ck.join("sub"),
        tmp.path().join("link-to-ck"),
        tmp.path().join("link-to-ck/sub"),
        ck.join("../vit-mae/./x"),
        tmp.path().to_path_buf(),
    ] {
        let e = convert(&o(out.clone())).unwrap_err().to_string();
        assert!(e.contains("overlaps the --"), "{}: {e}", out.display());
    }
    // A relative output into an input is refused the same way.
    let cwd = std::env::current_dir().unwrap();
    let rel = PathBuf::from(format!(
        "../{}/x",
        cwd.file_name().unwrap().to_string_lossy()
    ));
    let e = convert(&ConvertOptions {
        official: cwd.clone(),
        ..o(rel)
    })
    .unwrap_err()
    .to_string();
    assert!(e.contains("overlaps the --official"), "{e}");
    assert!(snapshot(&inputs) == before, "an input changed");
    // Beside the inputs is fine.
    convert(&o(tmp.path().join("out"))).unwrap();
    assert!(snapshot(&inputs) == before);
}

#[test]
fn a_flipped_byte_anywhere_in_a_converted_file_is_caught_at_load() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("m");
    convert(&opts("moto_gpt_finetuned_calvin", &dir)).unwrap();
    let ok = checkpoint::load_converted(&dir).unwrap();
    assert_eq!(ok.0.format_version, moto::config::FORMAT_VERSION);
    assert_eq!(
        moto::checkpoint::inspect::verify(&dir)
            .unwrap()
            .matches(": ok")
            .count(),
        2
    );
    let gpu = gpu();
    for name in ["model.safetensors", "tokenizer.json"] {
        let path = dir.join(name);
        let good = std::fs::read(&path).unwrap();
        let mut rng = 0x2545F4914F6CDD1Du64;
        let mut at = vec![0, 9, good.len() / 2, good.len() - 1];
        if name == "model.safetensors" {
            // Inside the JSON header and the first byte of tensor data.
            let header = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
            at.extend([8 + header / 2, 8 + header]);
        }
        for _ in 0..4 {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            at.push((rng % good.len() as u64) as usize);
        }
        for i in at {
            let mut bad = good.clone();
            bad[i] ^= 0x10;
            std::fs::write(&path, &bad).unwrap();
            let e = moto::models::moto_gpt::MotoGpt::load(&gpu, &dir)
                .err()
                .unwrap_or_else(|| panic!("{name} byte {i} flipped: loaded"))
                .to_string();
            assert!(
                e.contains(name) && e.contains("checksum"),
                "{name} byte {i}: {e}"
            );
            let v = moto::checkpoint::inspect::verify(&dir)
                .unwrap_err()
                .to_string();
            assert!(v.contains(name), "{v}");
        }
        std::fs::write(&path, &good).unwrap();
    }
    moto::models::moto_gpt::MotoGpt::load(&gpu, &dir).unwrap();
}

#[test]
fn a_folder_without_checksums_loads_unverified_and_a_missing_entry_is_an_error() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("m");
    convert(&opts("latent_motion_tokenizer", &dir)).unwrap();
    let p = dir.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    let sums = v.as_object_mut().unwrap().remove("checksums").unwrap();
    std::fs::write(&p, v.to_string()).unwrap();
    expect(
        &checkpoint::load_converted(&dir).unwrap_err().to_string(),
        "records no checksum for model.safetensors",
    );
    v["format_version"] = 1.into();
    std::fs::write(&p, v.to_string()).unwrap();
    checkpoint::load_converted(&dir).unwrap();
    expect(
        &moto::checkpoint::inspect::verify(&dir).unwrap(),
        "unverified",
    );
    v["format_version"] = 3.into();
    v["checksums"] = sums;
    std::fs::write(&p, v.to_string()).unwrap();
    expect(
        &checkpoint::load_converted(&dir).unwrap_err().to_string(),
        "format version 3 is not supported",
    );
}

/// Paths to every number in a JSON tree.
fn numbers(v: &serde_json::Value, at: &mut Vec<String>, out: &mut Vec<(Vec<String>, bool)>) {
    match v {
        serde_json::Value::Number(n) => out.push((at.clone(), n.is_u64())),
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                at.push(k.clone());
                numbers(x, at, out);
                at.pop();
            }
        }
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                at.push(i.to_string());
                numbers(x, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn at_mut<'a>(v: &'a mut serde_json::Value, path: &[String]) -> &'a mut serde_json::Value {
    path.iter().fold(v, |v, k| {
        if v.is_array() {
            &mut v[k.parse::<usize>().unwrap()]
        } else {
            &mut v[k.as_str()]
        }
    })
}

#[test]
fn every_number_of_config_json_zero_huge_or_mistyped_is_a_clean_error() {
    let tmp = tempfile::tempdir().unwrap();
    let gpu = gpu();
    for model in ["latent_motion_tokenizer", "moto_gpt_finetuned_rt1"] {
        let dir = tmp.path().join(model);
        convert(&opts(model, &dir)).unwrap();
        let p = dir.join("config.json");
        let good: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
        let mut paths = Vec::new();
        numbers(&good, &mut Vec::new(), &mut paths);
        assert!(paths.len() > 30, "{model}: {} numbers", paths.len());
        for (path, integer) in &paths {
            let name = path.join(".");
            // Floats that may be 0 or any finite value (a mean, a probability at 0) must load or fail
            // cleanly; every size and every epsilon must be refused.
            let free = !integer && !name.ends_with("eps");
            let values: [(serde_json::Value, bool); 4] = [
                (
                    0.into(),
                    !free
                        || name.ends_with("std.0")
                        || name.ends_with("std.1")
                        || name.ends_with("std.2"),
                ),
                (
                    if *integer {
                        serde_json::Value::from(1u64 << 40)
                    } else {
                        1e300.into()
                    },
                    !free || name.contains("probability"),
                ),
                (
                    if *integer {
                        serde_json::Value::from(u64::MAX)
                    } else {
                        (-1e300).into()
                    },
                    !free || name.contains("probability"),
                ),
                ("12".into(), true),
            ];
            for (value, must_fail) in values {
                let mut v = good.clone();
                *at_mut(&mut v, path) = value.clone();
                std::fs::write(&p, v.to_string()).unwrap();
                let r = if model.starts_with("latent") {
                    moto::models::tokenizer::LatentMotionTokenizer::load(&gpu, &dir).map(|_| ())
                } else {
                    moto::models::moto_gpt::MotoGpt::load(&gpu, &dir).map(|_| ())
                };
                match r {
                    Err(e) => assert!(
                        e.to_string().contains("config.json"),
                        "{model} {name} = {value}: {e}"
                    ),
                    Ok(()) => assert!(!must_fail, "{model}: {name} = {value} loaded"),
                }
            }
        }
        std::fs::write(&p, good.to_string()).unwrap();
    }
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
