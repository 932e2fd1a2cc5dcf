//! Where the CLI's few environment variables become typed options: the library reads none.
//!
//! | variable | what it sets |
//! |---|---|
//! | `MOTO_ADAPTER` | `--adapter` (clap reads it) |
//! | `MOTO_NO_F16`, `MOTO_NO_SUBGROUP` | `--no-f16`, `--no-subgroup` (clap reads them) |
//! | `MOTO_KERNELS_FOR` | `--kernels-for` (clap reads it) |
//! | `MOTO_WEIGHTS` | the shipped demo weights and samples, for a binary moved off its source tree |
//! | `MOTO_API_KEY` | `serve --api-key` (clap reads it) |
//! | `LP_NATIVE_VECTOR_WIDTH` | llvmpipe's own; set to 512 here where the CPU runs it at full rate |

use moto::gpu::lavapipe::vectors;
use std::path::PathBuf;

/// The shipped demo weights and sample frames: `MOTO_WEIGHTS`, else the source tree's.
pub fn weights_dir() -> PathBuf {
    std::env::var_os("MOTO_WEIGHTS")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(moto::SOURCE_WEIGHTS_DIR))
}

/// Asks llvmpipe for 512-bit vectors where this CPU runs them at full rate and the user has not
/// set the variable (see `moto::gpu::lavapipe::vectors`). Call first thing in `main`, before
/// any thread exists: it changes the environment.
pub fn choose_vector_width() -> vectors::WidthChoice {
    let choice = vectors::choose_width(
        std::env::var_os(vectors::VAR).map(|v| v.to_string_lossy().into_owned()),
    );
    if let Some(v) = choice.value_to_set() {
        // SAFETY (of the environment): no other thread exists yet, see above.
        std::env::set_var(vectors::VAR, v);
    }
    choice
}

/// Mesa's window-system probing complains on headless machines without `XDG_RUNTIME_DIR`;
/// set before any thread exists.
pub fn headless_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
}
