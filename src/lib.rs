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

/// The shipped demo weights and sample frames in the source tree this crate was built from
/// (the CLI lets `MOTO_WEIGHTS` point elsewhere, for a binary run on another machine).
pub const SOURCE_WEIGHTS_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/weights");
