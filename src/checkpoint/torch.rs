//! `torch.save` zip checkpoints: `<archive>/data.pkl` (a pickled OrderedDict of tensors) plus one
//! raw little-endian storage per tensor under `<archive>/data/<key>`.

use super::pickle::{self, StorageType, TensorRef, Value};
use super::{HostDType, HostTensor, TensorMap};
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

fn host_dtype(s: StorageType) -> HostDType {
    match s {
        StorageType::F32 => HostDType::F32,
        StorageType::F64 => HostDType::F64,
        StorageType::F16 => HostDType::F16,
        StorageType::BF16 => HostDType::BF16,
        StorageType::I64 => HostDType::I64,
        StorageType::I32 | StorageType::I16 | StorageType::I8 => HostDType::I32,
        StorageType::U8 => HostDType::U8,
        StorageType::Bool => HostDType::Bool,
    }
}

/// Materialises a (possibly strided) view of a storage as a contiguous tensor.
fn materialise(
    name: &str,
    t: &TensorRef,
    storage: &[u8],
) -> std::result::Result<HostTensor, String> {
    let es = t.dtype.size();
    if matches!(t.dtype, StorageType::I16 | StorageType::I8) {
        return Err(format!(
            "tensor `{name}`: {:?} tensors are not supported",
            t.dtype
        ));
    }
    if (storage.len() as u64) < t.storage_numel.saturating_mul(es as u64) {
        return Err(format!(
            "tensor `{name}`: storage `{}` has {} bytes, expected {}",
            t.key,
            storage.len(),
            t.storage_numel * es as u64
        ));
    }
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    let numel = t
        .shape
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d))
        .ok_or_else(|| format!("tensor `{name}`: size overflows"))?;
    if numel > 0 {
        let last = t
            .shape
            .iter()
            .zip(&t.stride)
            .try_fold(t.offset, |a, (&d, &s)| {
                (d - 1).checked_mul(s).and_then(|x| a.checked_add(x))
            });
        match last {
            Some(l) if l < t.storage_numel => {}
            _ => {
                return Err(format!(
                    "tensor `{name}`: view {:?}/{:?}+{} exceeds its storage of {} elements",
                    t.shape, t.stride, t.offset, t.storage_numel
                ))
            }
        }
    }
    let mut data = Vec::with_capacity(numel as usize * es);
    let contiguous = {
        let mut expect = 1u64;
        let mut ok = true;
        for (&d, &s) in t.shape.iter().zip(&t.stride).rev() {
            if d > 1 && s != expect {
                ok = false;
            }
            expect *= d;
        }
        ok
    };
    if contiguous {
        let start = t.offset as usize * es;
        data.extend_from_slice(&storage[start..start + numel as usize * es]);
    } else {
        let mut idx = vec![0u64; shape.len()];
        for _ in 0..numel {
            let off = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<u64>();
            let b = off as usize * es;
            data.extend_from_slice(&storage[b..b + es]);
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < t.shape[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
    }
    let mut dtype = host_dtype(t.dtype);
    if dtype == HostDType::Bool {
        dtype = HostDType::U8;
    }
    Ok(HostTensor { dtype, shape, data })
}

/// Parses a torch zip checkpoint held in memory.
pub fn parse_torch(bytes: &[u8]) -> std::result::Result<TensorMap, String> {
    if bytes.len() >= 2 && bytes[0] == 0x80 && bytes[1] <= 5 {
        return Err("this is a legacy (pre-1.6, non-zip) torch checkpoint; re-save it with torch.save in the zip format".into());
    }
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| format!("not a torch zip checkpoint: {e}"))?;
    let names: Vec<String> = zip
        .file_names()
        .map(|n| n.map(|s| s.to_string()))
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("corrupt archive: {e}"))?;
    let pkl = names
        .iter()
        .find(|n| n.ends_with("/data.pkl") || *n == "data.pkl")
        .ok_or("no data.pkl in the archive")?
        .clone();
    let prefix = pkl.strip_suffix("data.pkl").unwrap_or("").to_string();
    let read = |zip: &mut zip::ZipArchive<std::io::Cursor<&[u8]>>,
                name: &str|
     -> std::result::Result<Vec<u8>, String> {
        let mut f = zip
            .by_name(name)
            .map_err(|e| format!("archive entry `{name}`: {e}"))?;
        let mut v = Vec::with_capacity(f.size() as usize);
        f.read_to_end(&mut v)
            .map_err(|e| format!("archive entry `{name}` is corrupt: {e}"))?;
        Ok(v)
    };
    if names.iter().any(|n| *n == format!("{prefix}byteorder")) {
        let bo = read(&mut zip, &format!("{prefix}byteorder"))?;
        if bo != b"little" {
            return Err(format!(
                "byte order `{}` is not supported",
                String::from_utf8_lossy(&bo)
            ));
        }
    }
    let value = pickle::parse(&read(&mut zip, &pkl)?).map_err(|e| format!("data.pkl: {e}"))?;
    let items = match value {
        Value::Dict(items) => items,
        v => {
            return Err(format!(
                "data.pkl holds {} instead of a state dict",
                short(&v)
            ))
        }
    };
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut out = TensorMap::new();
    for (k, v) in items {
        let name = match k {
            Value::Str(s) => s,
            k => return Err(format!("state dict key {} is not a string", short(&k))),
        };
        let t = match v {
            Value::Tensor(t) => t,
            v => {
                return Err(format!(
                    "state dict entry `{name}` is {} instead of a tensor",
                    short(&v)
                ))
            }
        };
        if !storages.contains_key(&t.key) {
            let data = read(&mut zip, &format!("{prefix}data/{}", t.key))?;
            storages.insert(t.key.clone(), data);
        }
        let ht = materialise(&name, &t, &storages[&t.key])?;
        if out.insert(name.clone(), ht).is_some() {
            return Err(format!("duplicate key `{name}`"));
        }
    }
    Ok(out)
}

fn short(v: &Value) -> String {
    let s = format!("{v:?}");
    if s.len() > 80 {
        format!("{}…", &s[..80])
    } else {
        s
    }
}

/// Reads a `pytorch_model.bin`.
pub fn read_torch(path: &Path) -> Result<TensorMap> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        path: path.into(),
        source: e,
    })?;
    parse_torch(&bytes).map_err(|msg| Error::file(path, msg))
}
