//! `cargo bench`: the model-stage tables of `moto bench tokenizer` and `moto bench gpt` on the
//! default adapter (MOTO_ADAPTER picks another; MOTO_BENCH_F16=1 stores the weights as f16).

mod common;

fn main() {
    let gpu = common::open();
    println!("model stage benchmarks on {}", gpu.adapter_name());
    let f16 = std::env::var("MOTO_BENCH_F16").is_ok_and(|v| v == "1");
    let print = |r: &moto::bench::Row| println!("{}", moto::bench::format_row(r));
    if let Err(e) = moto::bench::tokenizer(&gpu, 5, f16, print)
        .and_then(|_| moto::bench::gpt(&gpu, 5, f16, moto::SOURCE_WEIGHTS_DIR.as_ref(), print))
    {
        common::fail(e);
    }
}
