//! Checkpoint files: reading the official PyTorch `.bin` (zip + restricted pickle) and HF
//! safetensors, converting official folders, loading converted folders with key/shape checks.

pub mod convert;
pub mod inspect;
pub mod keys;
pub mod pickle;
pub mod torch;
pub mod yaml;

use crate::error::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// Element type of a host tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HostDType {
    F32,
    F16,
    BF16,
    F64,
    I64,
    I32,
    U8,
    Bool,
}

impl HostDType {
    pub fn size(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 => 2,
            Self::U8 | Self::Bool => 1,
        }
    }
    fn to_st(self) -> safetensors::Dtype {
        match self {
            Self::F32 => safetensors::Dtype::F32,
            Self::F16 => safetensors::Dtype::F16,
            Self::BF16 => safetensors::Dtype::BF16,
            Self::F64 => safetensors::Dtype::F64,
            Self::I64 => safetensors::Dtype::I64,
            Self::I32 => safetensors::Dtype::I32,
            Self::U8 => safetensors::Dtype::U8,
            Self::Bool => safetensors::Dtype::BOOL,
        }
    }
    fn from_st(d: safetensors::Dtype) -> Option<Self> {
        Some(match d {
            safetensors::Dtype::F32 => Self::F32,
            safetensors::Dtype::F16 => Self::F16,
            safetensors::Dtype::BF16 => Self::BF16,
            safetensors::Dtype::F64 => Self::F64,
            safetensors::Dtype::I64 => Self::I64,
            safetensors::Dtype::I32 => Self::I32,
            safetensors::Dtype::U8 => Self::U8,
            safetensors::Dtype::BOOL => Self::Bool,
            _ => return None,
        })
    }
}

/// A tensor in host memory, contiguous row-major, little-endian bytes.
#[derive(Clone, Debug, PartialEq)]
pub struct HostTensor {
    pub dtype: HostDType,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl HostTensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn from_f32(shape: &[usize], v: &[f32]) -> Self {
        HostTensor {
            dtype: HostDType::F32,
            shape: shape.to_vec(),
            data: bytemuck::cast_slice(v).to_vec(),
        }
    }
    /// Values as f32 (f16 / bf16 / f64 converted), an error for integer tensors.
    pub fn to_f32(&self) -> Result<Vec<f32>> {
        Ok(match self.dtype {
            HostDType::F32 => bytemuck::pod_collect_to_vec(&self.data),
            HostDType::F16 => self
                .data
                .chunks_exact(2)
                .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            HostDType::BF16 => self
                .data
                .chunks_exact(2)
                .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
                .collect(),
            HostDType::F64 => self
                .data
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32)
                .collect(),
            d => {
                return Err(Error::shape(format!(
                    "tensor of {d:?} is not floating point"
                )))
            }
        })
    }
}

/// Name → tensor, sorted by name.
pub type TensorMap = BTreeMap<String, HostTensor>;

/// Reads every tensor of a safetensors file.
pub fn read_safetensors(path: &Path) -> Result<TensorMap> {
    let bytes = std::fs::read(path).map_err(|e| Error::Io {
        path: path.into(),
        source: e,
    })?;
    parse_safetensors(&bytes).map_err(|msg| Error::file(path, msg))
}

pub fn parse_safetensors(bytes: &[u8]) -> std::result::Result<TensorMap, String> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| format!("not a valid safetensors file: {e}"))?;
    let mut out = TensorMap::new();
    for (name, view) in st.tensors() {
        let dtype = HostDType::from_st(view.dtype())
            .ok_or_else(|| format!("tensor `{name}` has unsupported dtype {:?}", view.dtype()))?;
        out.insert(
            name,
            HostTensor {
                dtype,
                shape: view.shape().to_vec(),
                data: view.data().to_vec(),
            },
        );
    }
    Ok(out)
}

/// Tensors (and string metadata) as the bytes of a safetensors file.
pub fn serialize_safetensors(
    tensors: &TensorMap,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> std::result::Result<Vec<u8>, String> {
    let views: Vec<(String, safetensors::tensor::TensorView)> = tensors
        .iter()
        .map(|(k, t)| {
            safetensors::tensor::TensorView::new(t.dtype.to_st(), t.shape.clone(), &t.data)
                .map(|v| (k.clone(), v))
        })
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| format!("cannot serialise: {e}"))?;
    safetensors::tensor::serialize(views, &metadata).map_err(|e| format!("cannot serialise: {e}"))
}

/// Writes tensors (and string metadata) as safetensors.
pub fn write_safetensors(
    path: &Path,
    tensors: &TensorMap,
    metadata: Option<std::collections::HashMap<String, String>>,
) -> Result<()> {
    let bytes = serialize_safetensors(tensors, metadata).map_err(|e| Error::file(path, e))?;
    std::fs::write(path, bytes).map_err(|e| Error::Io {
        path: path.into(),
        source: e,
    })
}

/// Reads a weights file by extension: `.safetensors`, or a torch zip checkpoint otherwise.
pub fn read_weights(path: &Path) -> Result<TensorMap> {
    if path.extension().is_some_and(|e| e == "safetensors") {
        read_safetensors(path)
    } else {
        torch::read_torch(path)
    }
}

/// The checksum `config.json` records for a file: xxh3-128 of its bytes, as hex. Fast enough
/// to verify at every load (a small fraction of parsing the file).
pub fn checksum(bytes: &[u8]) -> String {
    format!("{:032x}", xxhash_rust::xxh3::xxh3_128(bytes))
}

/// Whether a file's bytes match what `config.json` recorded for it; `None` where it records
/// nothing (a format 1 folder).
pub fn verify(conv: &crate::config::Converted, name: &str, bytes: &[u8]) -> Option<bool> {
    conv.checksums
        .get(name)
        .map(|want| *want == checksum(bytes))
}

/// Reads a file of a converted folder and verifies it against its recorded checksum.
pub fn read_verified(dir: &Path, conv: &crate::config::Converted, name: &str) -> Result<Vec<u8>> {
    let path = dir.join(name);
    if !path.exists() {
        return Err(Error::file(
            &path,
            format!("{name} is missing from this converted folder; convert the model again"),
        ));
    }
    let bytes = std::fs::read(&path).map_err(|e| Error::Io {
        path: path.clone(),
        source: e,
    })?;
    match verify(conv, name, &bytes) {
        Some(true) => Ok(bytes),
        Some(false) => Err(Error::file(&path, "content does not match the checksum recorded in config.json: the file is corrupt or was changed after conversion; convert the model again")),
        None if conv.format_version >= 2 => Err(Error::file(dir.join("config.json"), format!("records no checksum for {name}; convert the model again"))),
        None => Ok(bytes),
    }
}

/// Loads a converted folder: reads and validates `config.json`, verifies `model.safetensors`
/// against its checksum, checks every key and shape against the config (all problems in one
/// error) before anything reaches the GPU, and returns float tensors as f32 (an f16 folder is
/// widened on load).
pub fn load_converted(dir: &Path) -> Result<(crate::config::Converted, TensorMap)> {
    let conv = crate::config::Converted::load(dir)?;
    let path = dir.join("model.safetensors");
    let tensors = parse_safetensors(&read_verified(dir, &conv, "model.safetensors")?)
        .map_err(|msg| Error::file(&path, msg))?;
    keys::check(
        &format!("loading {}", dir.display()),
        &keys::expected(&conv),
        &tensors,
    )?;
    let mut out = TensorMap::new();
    for (k, t) in tensors {
        let v = t.to_f32().map_err(|_| {
            Error::file(
                dir.join("model.safetensors"),
                format!("`{k}` has dtype {:?}, expected floating point", t.dtype),
            )
        })?;
        out.insert(k, HostTensor::from_f32(&t.shape, &v));
    }
    Ok((conv, out))
}

/// Random weights for every key of `conv` (benchmarks at the released sizes): norm gains near
/// 1, everything else uniform with variance ≈ 1/fan_in, as f32.
pub fn random_weights(conv: &crate::config::Converted, seed: u64) -> TensorMap {
    let mut out = TensorMap::new();
    for (i, (name, shape)) in keys::expected(conv).into_iter().enumerate() {
        let n: usize = shape.iter().product();
        let fan_in = if shape.len() >= 2 {
            shape[1..].iter().product::<usize>()
        } else {
            1
        };
        let scale = (3.0 / fan_in.max(1) as f32).sqrt();
        let mut v = crate::bench::random_vec(n, seed.wrapping_add(i as u64));
        let norm_gain = (name.contains("norm") || name.contains("ln_")) && name.ends_with("weight");
        for x in &mut v {
            *x = if norm_gain {
                1.0 + 0.1 * *x
            } else {
                *x * scale
            };
        }
        out.insert(name, HostTensor::from_f32(&shape, &v));
    }
    out
}
