//! Kernel choices measured once per adapter and host, kept on disk by gpu/tuning.rs.
//!
//! lavapipe reports one adapter name on every x86 host, but its kernels do not run alike on
//! every CPU: with f32 texture weights, eight column groups per lane (matmul_sg8, half the X
//! broadcasts per FMA of four) ran 1.09–1.46x faster than four on an AMD EPYC host, where the
//! four-group kernel reached under 30% of the host's FMA peak. So the cost of eight groups is
//! measured against four on the host itself, at a shape where neither pads, and the matmul
//! picks per shape with its padding model ([`matmul::texture_column_groups`]). Both kernels sum each
//! output in the same order, so the choice changes no bit of any output.
//!
//! Likewise the queries per lane of the subgroup attention with K and V from a texture: 2 ran
//! faster than 4 on a Zen 3 EPYC host, 4 faster than 2 on a Zen 5 one (1.09–1.23x from 41 to
//! 403 queries), so the two are timed on the host ([`attn_texture_qpl`]). Each query's sum runs
//! over the keys in the same order either way: no output bit changes.

use super::matmul::{self, Epilogue, PackedWeight, Variant, WeightLayout};
use crate::error::Result;
use crate::gpu::Gpu;
use std::sync::Arc;
use std::time::Instant;

/// What [`sg8_cost`] measures (the first part of its cache key), with X read from a scratch
/// texture (gpu/scratch.rs), each kernel at its row tile there
/// ([`matmul::X_TEXTURE_ROWS_PER_LANE`]).
pub const SG8_COST: &str = "matmul_sg8 cost per padded row and column, X from a texture, 1 row per lane (matmul_sg4 = 0.90)";
/// [`SG8_COST`] with X read from its buffer (`MOTO_MM_NO_XTEX`).
pub const SG8_COST_X_BUFFER: &str = "matmul_sg8 cost per column (matmul_sg4 = 0.74)";

/// The cache key's first part for this device's X loads.
pub fn sg8_what(gpu: &Gpu) -> &'static str {
    if gpu.overrides.mm_no_xtex {
        SG8_COST_X_BUFFER
    } else {
        SG8_COST
    }
}

/// Whether the adapter runs the f32 texture-weight subgroup kernels, where eight groups are a
/// choice: CPU adapters with a fixed subgroup size and read-only storage textures.
pub fn sg8_applies(gpu: &Gpu) -> bool {
    gpu.kernel_device() == wgpu::DeviceType::Cpu
        && gpu.caps.subgroup.is_some()
        && matmul::weight_texture_wanted(gpu, 1024, 1024, false)
        && !gpu.overrides.mm_no_sg8
        && !gpu.overrides.mm_no_sg4
}

/// The measured cost per padded column of matmul_sg8 (in [`matmul::column_groups`]'s units) if
/// this process knows it; recording a matmul never measures (see [`prepare`]).
pub fn sg8_cost(gpu: &Gpu) -> Option<f64> {
    gpu.tuned_known(sg8_what(gpu))
}

/// Measures what the kernels of this adapter choose by, for a model whose widest matmul has
/// `widest` output columns and whose longest attention `queries` queries, where the cache file
/// does not hold it yet: model loads call it, so a forward never stops to measure. Returns the
/// eight-group cost.
pub fn prepare(gpu: &Arc<Gpu>, widest: usize, queries: usize) -> Option<f64> {
    if gpu.overrides.tune_off {
        return None;
    }
    prepare_in(
        gpu,
        crate::gpu::tuning::cache_file().as_deref(),
        widest,
        queries,
    )
}

/// [`prepare`] with the cache file `file` (tests), whether or not tuning is off.
pub fn prepare_in(
    gpu: &Arc<Gpu>,
    file: Option<&std::path::Path>,
    widest: usize,
    queries: usize,
) -> Option<f64> {
    if attn_qpl_applies(gpu) && attn_qpl_matters(gpu, queries) {
        gpu.tuned_in(file, ATTN_QPL, || measure_attn_qpl(gpu));
    }
    if !sg8_applies(gpu) || !sg8_fits(gpu, widest) {
        return None;
    }
    gpu.tuned_in(file, sg8_what(gpu), || measure_sg8_cost(gpu))
}

/// What [`attn_texture_qpl`] measures (the first part of its cache key).
pub const ATTN_QPL: &str =
    "attention_sg time at 2 queries per lane over 4, Q, K and V from a texture";

/// Whether the subgroup attention on this adapter reads K and V from a texture, where 2 or 4
/// queries per lane are a choice: CPU adapters with a fixed subgroup size and read-only storage
/// textures, queries per lane not fixed by `MOTO_ATTN_QPL`.
pub fn attn_qpl_applies(gpu: &Gpu) -> bool {
    gpu.kernel_device() == wgpu::DeviceType::Cpu
        && gpu.caps.subgroup.is_some()
        && gpu.caps.storage_texture
        && !gpu.overrides.attn_no_tex
        && gpu.overrides.attn_qpl.is_none()
}

/// Whether an attention of `queries` queries would take 4 per lane if allowed (more than two
/// subgroups' worth at 2: attention::queries_per_lane); models of fewer measure nothing.
fn attn_qpl_matters(gpu: &Gpu, queries: usize) -> bool {
    gpu.caps
        .subgroup
        .is_some_and(|sg| queries > 2 * sg as usize)
}

/// Most queries per lane of the subgroup attention where K and V come from a texture: 4 where
/// the measurement on this adapter found 4 faster than 2 (if this process knows it; recording
/// never measures), else 2.
pub fn attn_texture_qpl(gpu: &Gpu) -> u32 {
    match gpu.tuned_known(ATTN_QPL) {
        Some(r) if r > 1.0 => 4,
        _ => 2,
    }
}

/// Times the subgroup attention at 2 and at 4 queries per lane over a fused QKV projection read
/// from a texture, as the models' self-attention runs (12 heads of 64, 256 queries: whole
/// subgroups at both for subgroups of up to 32 lanes, one key per tile as from a texture);
/// returns t2 / t4 (`time_ratio`).
pub fn measure_attn_qpl(gpu: &Arc<Gpu>) -> Result<f64> {
    use super::attention::{self, Attention, AttnKernel};
    let (heads, n, d) = (12, 256, 64);
    let w = heads * d;
    let qkv: Vec<f32> = (0..n * 3 * w)
        .map(|i| ((i * 7919) % 997) as f32 / 997.0 - 0.5)
        .collect();
    let qkv = gpu.upload_f32("tune.qkv", &qkv, &[n, 3 * w])?;
    let run = |queries: u32| {
        let a = Attention {
            kernel: AttnKernel::SubgroupTile { queries, keys: 1 },
            ..Attention::fused_qkv(&qkv, 1, n, heads, d, 0.125)
        };
        time_submission(gpu, |g| attention::attention(g, &a))
    };
    time_ratio(|| run(2), || run(4))
}

/// Seconds of one submission of what `record` records, up to reading back one row of its output.
fn time_submission(
    gpu: &Arc<Gpu>,
    record: impl FnOnce(&mut crate::gpu::Graph) -> Result<crate::gpu::Tensor>,
) -> Result<f64> {
    let mut g = gpu.graph();
    let out = record(&mut g)?;
    let h = g.read(&out.rows_view(0, 1)?);
    let t = Instant::now();
    g.submit()?.f32(h);
    Ok(t.elapsed().as_secs_f64())
}

/// The time of `a` over that of `b` (each returns its run's seconds): one run of each to build
/// and compile, then the median of seven ratios of runs side by side. Where a run's speed
/// changes from one run to the next (lavapipe's compute threads left to the scheduler on a
/// 2-vCPU VM ran a kernel at 4.2 ms, with a run at 2.1–2.7 ms now and then; see
/// gpu/cpu_threads.rs), each ratio compares runs made at about the same speed: the fastest
/// run of each, which one such outlier decides, measured 0.77–0.82 where the ratios of their
/// pairs read 1.23–1.26.
fn time_ratio(
    mut a: impl FnMut() -> Result<f64>,
    mut b: impl FnMut() -> Result<f64>,
) -> Result<f64> {
    a()?;
    b()?;
    let mut ratios = (0..7)
        .map(|_| Ok(a()? / b()?))
        .collect::<Result<Vec<f64>>>()?;
    ratios.sort_by(f64::total_cmp);
    Ok(ratios[ratios.len() / 2])
}

/// Whether a matmul of `n` output columns fills one matmul_sg8 workgroup (8 vec4 columns per
/// lane of one subgroup): narrower ones never take eight groups, so a model of only those
/// measures nothing.
fn sg8_fits(gpu: &Gpu, n: usize) -> bool {
    gpu.caps.subgroup.is_some_and(|sg| n >= 32 * sg as usize)
}

/// Times matmul_sg8 against matmul_sg4 at 240×1024×1024 (whole row tiles and column groups for
/// both: 30 tiles of 8 rows each with X from the scratch texture, else 10 of 24 and 6 of 40),
/// fastest of seven alternating runs each after one to build and compile, and returns eight
/// groups' cost per padded row and column: [`matmul::sg4_cost`] × t8 / t4. (Of three runs
/// each, one process in six measured 0.50 where the others measured 0.73–0.77, X from buffers.)
pub fn measure_sg8_cost(gpu: &Arc<Gpu>) -> Result<f64> {
    eprintln!("moto: timing the f32 matmul at four and eight column groups per lane on this adapter, once (on lavapipe mostly their compilation: up to a minute)");
    let (m, k, n) = (240, 1024, 1024);
    let w: Vec<f32> = (0..k * n)
        .map(|i| ((i * 7919) % 997) as f32 / 997.0 - 0.5)
        .collect();
    let pw = PackedWeight::new_in(
        gpu,
        "tune.w",
        &w,
        k,
        n,
        WeightLayout::OutIn,
        None,
        false,
        true,
    )?;
    let x = gpu.upload_f32("tune.x", &vec![0.25; m * k], &[m, k])?;
    let run = |v: Variant| {
        time_submission(gpu, |g| {
            matmul::matmul_variant(g, &x, &pw, Epilogue::default(), v)
        })
    };
    run(Variant::Subgroup4)?;
    run(Variant::Subgroup8)?;
    let (mut t4, mut t8) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..7 {
        t4 = t4.min(run(Variant::Subgroup4)?);
        t8 = t8.min(run(Variant::Subgroup8)?);
    }
    Ok(matmul::sg4_cost(!gpu.overrides.mm_no_xtex) * t8 / t4)
}
