//! moto: the Moto robot-learning models (latent motion tokenizer, Moto-GPT, fine-tuned policy)
//! on any GPU through hand-written WGSL compute shaders.
//!
//! Layers, each using only those below it: [`gpu`] runtime → [`ops`] kernels → nn blocks →
//! models → pipelines → cli.

pub mod bench;
pub mod checkpoint;
pub mod config;
pub mod error;
pub mod gpu;
pub mod image;
pub mod models;
pub mod nn;
pub mod ops;
pub mod pipelines;
pub mod server;

pub use error::{Error, Result};
pub use gpu::{Gpu, GpuOptions, Graph, Tensor};

/// The shipped demo weights and sample frames: `MOTO_WEIGHTS`, else `weights/` of the source
/// tree this binary was built from (a binary run on another machine sets `MOTO_WEIGHTS`).
pub fn shipped_weights_dir() -> std::path::PathBuf {
    std::env::var_os("MOTO_WEIGHTS")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("weights"))
}
