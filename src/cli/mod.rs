//! Command implementations shared by the `moto` binary.

pub mod demo;
pub mod gpt;
pub mod kernels;
pub mod options;
pub mod tokenizer;

use moto::checkpoint::{write_safetensors, HostDType, HostTensor, TensorMap};
use moto::error::{Error, Result};
use std::io::IsTerminal;
use std::path::Path;

/// A progress bar on stderr for more than a few items, unless quiet or not a terminal.
pub fn progress(total: usize, quiet: bool, what: &str) -> Option<indicatif::ProgressBar> {
    if quiet || total <= 4 || !std::io::stderr().is_terminal() {
        return None;
    }
    let pb = indicatif::ProgressBar::new(total as u64);
    pb.set_style(
        indicatif::ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} {elapsed}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    pb.set_message(what.to_string());
    Some(pb)
}

/// Collects named tensors for `--dump FILE.safetensors`.
#[derive(Default)]
pub struct Dump {
    map: TensorMap,
}

impl Dump {
    pub fn f32(&mut self, name: &str, shape: &[usize], v: &[f32]) {
        self.map.insert(name.into(), HostTensor::from_f32(shape, v));
    }
    pub fn i64(&mut self, name: &str, shape: &[usize], v: impl IntoIterator<Item = i64>) {
        let data: Vec<u8> = v.into_iter().flat_map(|x| x.to_le_bytes()).collect();
        self.map.insert(
            name.into(),
            HostTensor {
                dtype: HostDType::I64,
                shape: shape.to_vec(),
                data,
            },
        );
    }
    pub fn into_map(self) -> TensorMap {
        self.map
    }
    pub fn write(&self, path: &Path) -> Result<()> {
        write_atomic(path, |tmp| write_safetensors(tmp, &self.map, None))
    }
}

/// Writes through a temporary file in the same folder and renames it over `path`, so an error
/// never leaves a partial output behind.
pub fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    if !dir.is_dir() {
        return Err(Error::file(dir, "output folder does not exist"));
    }
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_string())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.partial-{}.{ext}", std::process::id()));
    // Errors name the user's path, not the temporary one.
    let r = write(&tmp)
        .map_err(|e| match e {
            Error::File { path: p, msg } if p == tmp => Error::File {
                path: path.into(),
                msg,
            },
            Error::Io { path: p, source } if p == tmp => Error::Io {
                path: path.into(),
                source,
            },
            e => e,
        })
        .and_then(|_| {
            std::fs::rename(&tmp, path).map_err(|e| Error::Io {
                path: path.into(),
                source: e,
            })
        });
    if r.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    r
}
