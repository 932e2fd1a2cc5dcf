//! `cargo bench`: the kernel table of `moto bench kernels` on the default adapter
//! (MOTO_ADAPTER picks another; MOTO_BENCH_QUICK=1 skips 2048³).

mod common;

fn main() {
    let gpu = common::open();
    println!("kernel benchmarks on {}", gpu.adapter_name());
    let quick = std::env::var("MOTO_BENCH_QUICK").is_ok_and(|v| v == "1");
    if let Err(e) =
        moto::bench::kernels(&gpu, quick, |r| println!("{}", moto::bench::format_row(r)))
    {
        common::fail(e);
    }
}
