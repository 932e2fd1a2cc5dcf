//! One error type for the whole engine: every failure a user can cause is a value, never a panic.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("no GPU adapter found{detail}. Install a Vulkan driver (on Debian/Ubuntu: `apt-get install mesa-vulkan-drivers libvulkan1` gives the lavapipe CPU driver) or pick another adapter with --adapter / MOTO_ADAPTER")]
    NoAdapter { detail: String },

    #[error("could not open the GPU device: {0}")]
    Device(String),

    #[error("the GPU device was lost: {0}")]
    DeviceLost(String),

    #[error("GPU error: {0}")]
    Gpu(String),

    #[error("tensor `{name}` needs {bytes} bytes but the adapter allows at most {limit} bytes per storage binding")]
    TooLarge {
        name: String,
        bytes: u64,
        limit: u64,
    },

    #[error("shape error: {0}")]
    Shape(String),

    #[error("invalid input: {0}")]
    Input(String),

    #[error("{path}: {msg}")]
    File { path: PathBuf, msg: String },

    #[error("I/O error on {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn shape(msg: impl Into<String>) -> Self {
        Error::Shape(msg.into())
    }
    pub fn input(msg: impl Into<String>) -> Self {
        Error::Input(msg.into())
    }
    pub fn file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::File {
            path: path.into(),
            msg: msg.into(),
        }
    }
}
