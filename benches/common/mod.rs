//! Shared by the `cargo bench` targets: the default adapter opened as the moto binary opens it,
//! and errors reported as the binary reports them.

use std::sync::Arc;

/// The default adapter (MOTO_ADAPTER picks another), llvmpipe's vector width chosen before it
/// loads, as the moto binary does; exits with the error where none opens.
pub fn open() -> Arc<moto::Gpu> {
    use moto::gpu::lavapipe::vectors;
    let current = std::env::var_os(vectors::VAR).map(|v| v.to_string_lossy().into_owned());
    if let Some(v) = vectors::choose_width(current).value_to_set() {
        std::env::set_var(vectors::VAR, v);
    }
    moto::Gpu::new(&moto::GpuOptions {
        adapter: std::env::var("MOTO_ADAPTER").ok(),
        ..Default::default()
    })
    .unwrap_or_else(|e| fail(e))
}

/// Prints `e` and exits with status 1.
pub fn fail(e: moto::Error) -> ! {
    eprintln!("error: {e}");
    std::process::exit(1)
}
