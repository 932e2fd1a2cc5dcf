//! LayerNorm (ViT eps 1e-12, GPT eps 1e-5) and T5 RMSNorm (eps 1e-6) over the last dim.

use super::template::fill;
use super::u32_of;
use super::uniform::Uniform;
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

/// A norm kernel over element type E: `$elem` (norm_f32.wgsl or norm_vec4.wgsl), then
/// norm_common.wgsl, then `$files` (the kernel last).
macro_rules! norm_source {
    ($elem:literal, $($files:literal),+) => {
        concat!(include_str!(concat!("../../shaders/", $elem)), include_str!("../../shaders/norm_common.wgsl"), $(include_str!(concat!("../../shaders/", $files))),+)
    };
}
pub const SOURCE: &str = norm_source!("norm_f32.wgsl", "workgroup_sum.wgsl", "norm.wgsl");
pub const SOURCE_SG: &str = norm_source!("norm_f32.wgsl", "norm_sg.wgsl");
pub const SOURCE_VEC4: &str = norm_source!("norm_vec4.wgsl", "workgroup_sum.wgsl", "norm.wgsl");
pub const SOURCE_SG_VEC4: &str = norm_source!("norm_vec4.wgsl", "norm_sg.wgsl");

crate::uniform! {
    /// norm_common.wgsl's `Params`: offsets, strides and `n` in elements of E, `d` in floats.
    pub struct NormParams {
        pub rows: u32, pub d: u32, pub x_off: u32, pub y_off: u32,
        pub ldx: u32, pub ldy: u32, pub eps: f32, pub g_off: u32,
        pub b_off: u32, pub n: u32, pub rps: u32, pub _p2: u32,
    }
}

/// Most vec4 chunks per lane the register-row kernel holds (a row of 2048 floats at 8 lanes).
const MAX_CHUNKS_PER_LANE: usize = 64;

/// Source of the register-row kernel: norm_sg.wgsl with vec4 elements whose lanes load their
/// `nr` chunks of the row once, into named values, and take both statistics and the output
/// from there, where the three passes of norm_sg.wgsl read the row three times (on lavapipe
/// each storage-buffer load is a per-lane, per-word bounds-checked loop, so loads set a norm's
/// cost). Each subgroup normalizes `p.rps` consecutive rows with γ and β loaded once
/// ([`rows_per_subgroup`]; a parameter, so every row count shares the pipeline). The sums run
/// in the same order (the same bits). Unrolled by the host for the adapter's fixed subgroup
/// size: lavapipe would index a local array per lane, through memory. Workgroups of `nsg`
/// subgroups of `sg` lanes (8 subgroups of 64 invocations, or one subgroup for a few rows on
/// CPU adapters). The subgroups per workgroup are a constant of the source, not the
/// `num_subgroups` builtin: with the builtin, llvmpipe (Mesa 22.3, 8- and 4-lane subgroups)
/// compiled the one-chunk kernel (rows of at most 4·sg floats) at 8 subgroups so that
/// subgroups 4–7 wrote nothing, where any change to the expression (`min(nsg, 8u)`) or to
/// either early return compiled it right.
/// With `tex`, the rows are read from the scratch texture `xt` (binding 4, the params at 5)
/// that [`record`] copies them into: lavapipe fetches a texel in one 16-byte load per lane.
pub fn source_sg_rows(nr: u32, nsg: u32, sg: u32, tex: bool) -> Result<String> {
    let wg = nsg * sg;
    // γ and β once per subgroup, for its p.rps rows; a subgroup past the last row loads nothing
    // (a 1-row LayerNorm in 64-invocation workgroups is mostly such subgroups).
    let mut b = String::from("if (unit * p.rps >= p.rows) { return; } // uniform per subgroup\n    let df = f32(p.d);\n    ");
    for r in 0..nr {
        b += &format!("let i{r} = lane + {r}u * sg; let g{r} = gamma[p.g_off + min(i{r}, p.n - 1u)]; var bt{r} = E(0.0); if (!RMS) {{ bt{r} = beta[p.b_off + min(i{r}, p.n - 1u)]; }}\n    ");
    }
    b += "for (var rr = 0u; rr < p.rps; rr++) {\n    let row = unit * p.rps + rr;\n    if (row >= p.rows) { return; } // uniform per subgroup\n    let xo = p.x_off + row * p.ldx;\n    let yo = p.y_off + row * p.ldy;\n    var s = E(0.0);\n    ";
    for r in 0..nr {
        let load = if tex {
            format!("bitcast<vec4<f32>>(textureLoad(xt, vec2<u32>(i{r}, row)))")
        } else {
            format!("x[xo + i{r}]")
        };
        b += &format!("var x{r} = E(0.0); if (i{r} < p.n) {{ x{r} = {load}; }} s += x{r};\n    ");
    }
    b += "var mean = 0.0;\n    if (!RMS) { mean = subgroupAdd(hsum(s)) / df; }\n    var q = E(0.0);\n    ";
    for r in 0..nr {
        // Chunks past the row add 0 (the same bits as skipping them).
        b +=
            &format!("let c{r} = select(E(0.0), x{r} - mean, i{r} < p.n); q += c{r} * c{r};\n    ");
    }
    b += "let inv = 1.0 / sqrt(subgroupAdd(hsum(q)) / df + p.eps);\n    ";
    for r in 0..nr {
        b += &format!("if (i{r} < p.n) {{ var v = c{r} * inv * g{r}; if (!RMS) {{ v += bt{r}; }} y[yo + i{r}] = v; }}\n    ");
    }
    b += "}";
    let kernel = fill(
        "norm_sg_rows.wgsl",
        SG_ROWS,
        &[
            (
                "TEXTURE",
                if tex {
                    "@group(0) @binding(4) var xt: texture_storage_2d<rgba32uint, read>;"
                } else {
                    ""
                },
            ),
            ("PARAMS_BINDING", if tex { "5" } else { "4" }),
            ("WG", &wg.to_string()),
            ("NSG", &nsg.to_string()),
            ("BODY", &b),
        ],
    )?;
    Ok(format!("{VEC4_COMMON}{kernel}"))
}
/// norm_vec4.wgsl and norm_common.wgsl, which the register-row kernel follows.
const VEC4_COMMON: &str = concat!(
    include_str!("../../shaders/norm_vec4.wgsl"),
    include_str!("../../shaders/norm_common.wgsl")
);
const SG_ROWS: &str = include_str!("../../shaders/norm_sg_rows.wgsl");

const BINDINGS: &[BindKind] = &[
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
];
/// BINDINGS and the rows' scratch texture.
const BINDINGS_TEX: &[BindKind] = &[
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::TextureU32,
];
const fn kernel(name: &'static str, source: &'static str) -> KernelDesc {
    KernelDesc {
        name,
        source,
        entry: "main",
        bindings: BINDINGS,
    }
}
/// [workgroup, subgroup] kernels, by element type [f32, vec4].
const KERNELS: [[KernelDesc; 2]; 2] = [
    [kernel("norm", SOURCE), kernel("norm_vec4", SOURCE_VEC4)],
    [
        kernel("norm_sg", SOURCE_SG),
        kernel("norm_sg_vec4", SOURCE_SG_VEC4),
    ],
];

/// Which norm kernel to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormKernel {
    /// One row per subgroup where the subgroup size is fixed (with vec4 rows that fit, held in
    /// registers and read once), else one row per workgroup.
    Auto,
    /// One row per subgroup, read from the buffer in each of the three passes (the kernel
    /// `Auto` ran before the register-row one: its reference).
    SubgroupPasses,
    /// One row per workgroup, reduced in workgroup memory (any adapter).
    Workgroup,
    /// `Auto` with f32 loads even where the rows allow vec4 (the reference for the vec4 path).
    Scalar,
}

/// Workgroups for one-workgroup-per-row kernels: rows beyond 65535 spill into y.
pub(crate) fn row_groups(rows: usize) -> [u32; 3] {
    let x = rows.min(65535) as u32;
    [x, rows.div_ceil(65535) as u32, 1]
}

/// Rows each subgroup of the register-row kernel normalizes, for `rows` rows in workgroups of
/// `nsg` subgroups on a `device`: on CPU adapters up to MAX_ROWS_PER_SUBGROUP, loading γ and
/// β once for all of them (lavapipe: a norm's cost is its loads, and γ and β are two of every
/// three), while at least two workgroups remain (one per core). GPUs keep one row per subgroup
/// (more subgroups to spread).
pub fn rows_per_subgroup(rows: usize, nsg: u32, device: wgpu::DeviceType) -> u32 {
    if device != wgpu::DeviceType::Cpu {
        return 1;
    }
    (rows / (2 * nsg as usize).max(1)).clamp(1, MAX_ROWS_PER_SUBGROUP) as u32
}

/// Subgroups per workgroup and rows per subgroup of the register-row kernel for `rows` rows,
/// subgroups of `sg` lanes, on a `device`: 64-invocation workgroups at [`rows_per_subgroup`]
/// on GPUs. CPU adapters run a workgroup on one thread, its subgroups one after another, so
/// there each workgroup is one subgroup, normalizing up to 8 rows with γ and β loaded once
/// while at least two workgroups remain (on lavapipe faster than 8-subgroup workgroups at
/// every row count the models use).
pub fn row_tile(rows: usize, sg: u32, device: wgpu::DeviceType) -> (u32, u32) {
    if device == wgpu::DeviceType::Cpu {
        return (1, rows_per_subgroup(rows, 1, device));
    }
    let nsg = (64 / sg).max(1);
    (nsg, rows_per_subgroup(rows, nsg, device))
}

const MAX_ROWS_PER_SUBGROUP: usize = 8;

/// Records LayerNorm (RMSNorm with `rms`) of `x` with the chosen kernel.
pub fn record(
    g: &mut Graph,
    x: &Tensor,
    gamma: &Tensor,
    beta: Option<&Tensor>,
    eps: f32,
    rms: bool,
    kernel: NormKernel,
) -> Result<Tensor> {
    let d = x.cols();
    if gamma.numel() != d || beta.is_some_and(|b| b.numel() != d) || x.dtype != DType::F32 {
        return Err(Error::shape(format!(
            "norm: input {:?} vs weight {:?}",
            x.shape, gamma.shape
        )));
    }
    let y = g.gpu.alloc(&x.shape, DType::F32)?;
    let rows = x.rows();
    // vec4 elements where the row width and every offset allow (y starts at 0).
    let vec4 = kernel != NormKernel::Scalar
        && [d, x.offset, gamma.offset, beta.map_or(0, |b| b.offset)]
            .iter()
            .all(|v| v % 4 == 0);
    let e = if vec4 { 4 } else { 1 };
    let mut words = NormParams {
        rows: u32_of(rows, "rows")?,
        d: u32_of(d, "d")?,
        x_off: (x.offset / e) as u32,
        y_off: 0,
        ldx: (d / e) as u32,
        ldy: (d / e) as u32,
        eps,
        g_off: (gamma.offset / e) as u32,
        b_off: beta.map_or(0, |b| b.offset / e) as u32,
        n: (d / e) as u32,
        rps: 1, // rows per subgroup: set for the register-row kernel
        _p2: 0,
    };
    let binds = [
        Binding::T(x),
        Binding::T(gamma),
        beta.map_or(Binding::None, Binding::T),
        Binding::T(&y),
    ];
    let consts = [("RMS", rms as u32 as f64)];
    match (kernel, g.gpu.caps.subgroup) {
        (NormKernel::Auto | NormKernel::SubgroupPasses | NormKernel::Scalar, Some(sg))
            if sg <= 64 =>
        {
            let grid = row_groups(rows.div_ceil((64 / sg) as usize));
            let nr = (d / 4).div_ceil(sg as usize);
            if kernel == NormKernel::Auto && vec4 && nr <= MAX_CHUNKS_PER_LANE {
                let (nsg, rps) = row_tile(rows, sg, g.gpu.kernel_device());
                let grid = row_groups(rows.div_ceil((nsg * rps) as usize));
                words.rps = rps;
                // Row held in registers: x read once instead of three times.
                let nr = nr as u32;
                let xt = rows_texture(g, x, rows, d)?;
                let tex = xt.is_some();
                let source = super::generated(
                    "norm_sg_rows",
                    &[nr as u64, nsg as u64, sg as u64, tex as u64],
                    || source_sg_rows(nr, nsg, sg, tex),
                )?;
                let kd = KernelDesc {
                    name: "norm_sg_rows",
                    source,
                    entry: "main",
                    bindings: if tex { BINDINGS_TEX } else { BINDINGS },
                };
                let mut binds = binds.to_vec();
                if let Some(t) = &xt {
                    binds.push(Binding::Tex(&t.view));
                }
                g.dispatch(&kd, &consts, &binds, &words.bytes(), grid)?
            } else {
                g.dispatch(
                    &KERNELS[1][vec4 as usize],
                    &consts,
                    &binds,
                    &words.bytes(),
                    grid,
                )?
            }
        }
        _ => g.dispatch(
            &KERNELS[0][vec4 as usize],
            &consts,
            &binds,
            &words.bytes(),
            row_groups(rows),
        )?,
    }
    Ok(y)
}

/// Fewest rows a norm reads from a texture copy on CPU adapters (see [`rows_texture`]): on
/// lavapipe the copy costs more than it saves up to 16 rows and halves the norm's time at the
/// models' 197–237 rows.
const TEXTURE_MIN_ROWS: usize = 17;

/// On CPU adapters, `x`'s `rows` rows of `d` floats (contiguous, vec4-aligned) copied by the
/// queue into a scratch texture for the register-row kernel to read, where rows are 256-byte
/// multiples (d % 64 == 0: 768 and 1024) and the texture limit allows. A storage-buffer load on
/// lavapipe is a bounds-checked loop over the lanes for each word, where a texel is one load:
/// the copy and the texture reads together cost a third of the buffer reads at the models'
/// shapes. Other widths read their buffer: pack_x.wgsl,
/// which would fill the texture, reads the buffer the same way. So do fewer rows than
/// [`TEXTURE_MIN_ROWS`], where the copy costs more than it saves.
fn rows_texture(
    g: &mut Graph,
    x: &Tensor,
    rows: usize,
    d: usize,
) -> Result<Option<std::sync::Arc<crate::gpu::TextureWeights>>> {
    let gpu = &g.gpu;
    if rows < TEXTURE_MIN_ROWS
        || gpu.kernel_device() != wgpu::DeviceType::Cpu
        || !gpu.caps.storage_texture
        || gpu.overrides.norm_no_tex
        || !super::matmul::queue_copies(g, d, d)
        || !gpu.texture_fits(d / 4, rows)
    {
        return Ok(None);
    }
    let t = gpu.scratch_texture_for(crate::gpu::Scratch::Norm, d / 4, rows)?;
    super::matmul::fill_scratch(g, x, rows, d, d, &t)?;
    Ok(Some(t))
}

/// y = (x − mean)/sqrt(var + eps)·γ + β per row.
pub fn layer_norm(
    g: &mut Graph,
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f32,
) -> Result<Tensor> {
    record(g, x, gamma, Some(beta), eps, false, NormKernel::Auto)
}

/// y = x/sqrt(mean(x²) + eps)·γ per row (T5LayerNorm).
pub fn rms_norm(g: &mut Graph, x: &Tensor, gamma: &Tensor, eps: f32) -> Result<Tensor> {
    record(g, x, gamma, None, eps, true, NormKernel::Auto)
}

#[cfg(test)]
mod tests {
    use super::{row_tile, rows_per_subgroup};

    #[test]
    fn subgroups_take_several_rows_on_cpus_while_two_workgroups_remain() {
        let cpu = wgpu::DeviceType::Cpu;
        // Workgroups of 8 subgroups: 16 rows or fewer keep one row each, 197 rows take 8.
        assert_eq!(
            [1, 16, 31, 32, 64, 197, 4096].map(|r| rows_per_subgroup(r, 8, cpu)),
            [1, 1, 1, 2, 4, 8, 8]
        );
        assert_eq!(rows_per_subgroup(197, 8, wgpu::DeviceType::DiscreteGpu), 1);
    }

    #[test]
    fn cpus_take_one_subgroup_workgroups() {
        let (cpu, gpu) = (wgpu::DeviceType::Cpu, wgpu::DeviceType::DiscreteGpu);
        // One subgroup per workgroup on CPU adapters, half the rows each up to 8.
        assert_eq!(
            [1, 5, 7, 8, 16, 197].map(|r| row_tile(r, 8, cpu)),
            [(1, 1), (1, 2), (1, 3), (1, 4), (1, 8), (1, 8)]
        );
        assert_eq!(
            [1, 5, 197].map(|r| row_tile(r, 8, gpu)),
            [(8, 1), (8, 1), (8, 1)]
        );
        assert_eq!(row_tile(1, 32, gpu), (2, 1));
    }
}
