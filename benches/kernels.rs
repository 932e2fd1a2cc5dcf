//! `cargo bench`: the kernel table of `moto bench kernels` on the default adapter
//! (MOTO_ADAPTER picks another; MOTO_BENCH_QUICK=1 skips 2048³).

fn main() {
    // Before lavapipe loads, as the moto binary does.
    moto::gpu::cpu_vectors::prefer_native_width();
    let gpu = match moto::Gpu::new(&moto::GpuOptions::default()) {
        Ok(g) => g,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    println!("kernel benchmarks on {}", gpu.adapter_name());
    let quick = std::env::var("MOTO_BENCH_QUICK").is_ok_and(|v| v == "1");
    if let Err(e) = moto::bench::kernels(&gpu, quick, |r| println!("{}", moto::bench::format_row(r))) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
