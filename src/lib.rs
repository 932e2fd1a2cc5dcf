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
pub mod pipelines;
pub mod server;
pub mod ops;

pub use error::{Error, Result};
pub use gpu::{Gpu, GpuOptions, Graph, Tensor};
