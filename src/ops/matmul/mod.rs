//! Matmul with fused epilogue: Y = act(X·W + b) + R. Weights are packed once at load into
//! (Kp, Np) row-major f32 (K, N rounded up to 4, zero padded), from either the PyTorch Linear
//! layout (N, K) or the HF Conv1D layout (K, N), so one kernel serves both.

mod scratch;
mod source;
mod tiles;
mod weight;

pub use scratch::PACK_X;
use scratch::{direct_epilogue_texture, pack_residual, pack_x, x_texture_fits};
pub(crate) use scratch::{fill_scratch, queue_copies};
pub use source::*;
pub use tiles::*;
pub use weight::*;

use super::{generated, groups, params, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

const BINDINGS: &[BindKind] = &[
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::Read,
    BindKind::ReadWrite,
];

/// BINDINGS plus the weight's texture (binding 8; the params move to 9).
const BINDINGS_TEX: &[BindKind] = &[
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::TextureU32,
];

/// BINDINGS_TEX plus X's scratch texture (binding 9; the params move to 10).
const BINDINGS_XTEX: &[BindKind] = &[
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::TextureU32,
    BindKind::TextureU32,
];

/// BINDINGS_XTEX and the residual's scratch texture (binding 10).
const BINDINGS_XRTEX: &[BindKind] = &[
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::Read,
    BindKind::ReadWrite,
    BindKind::TextureU32,
    BindKind::TextureU32,
    BindKind::TextureU32,
];

/// Epilogue activation, applied after the bias and before the residual add.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    None = 0,
    /// Exact GELU, 0.5·x·(1 + erf(x/√2)) (HF "gelu").
    Gelu = 1,
    /// GELU, tanh approximation (HF "gelu_new").
    GeluTanh = 2,
    Relu = 3,
    Tanh = 4,
}

#[derive(Clone, Copy, Debug, Default)]
pub struct Epilogue<'a> {
    pub act: Option<Act>,
    /// Added after the activation; same shape as Y.
    pub residual: Option<&'a Tensor>,
}

/// Which kernel variant to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// Subgroup kernel when the adapter has a fixed subgroup size and M is not tiny.
    Auto,
    /// Portable kernel with TM rows per invocation (1 to 8).
    Portable(u32),
    /// Subgroup kernel, column groups per lane chosen by shape.
    Subgroup,
    /// Subgroup kernel with two column groups per lane (matmul_sg2), whatever the shape.
    Subgroup2,
    /// Subgroup kernel with four column groups per lane (matmul_sg4), whatever the shape: f32
    /// texture weights only (CPU adapters).
    Subgroup4,
    /// Workgroup-memory tiles of 16·TR rows × 64 columns (matmul_tiled), TR = 1, 2 or 4 rows
    /// per invocation: what GPUs run (buffer weights only).
    Tiled(u32),
    /// TM = 1 to 16 rows per workgroup, K split over 32 slices of invocations
    /// (matmul_splitk): what GPUs run at 1–16 rows (buffer weights only).
    SplitK(u32),
    /// 64 × 64 tiles on 16×16×16 f16 cooperative matrices with f32 accumulation
    /// (matmul_coop): adapters with `Caps::coop` (mm_coop) at more than 16 rows.
    Coop,
    /// matmul_coop with its cooperative-matrix operations emulated ([`coop_emulated_source`]):
    /// checks the rest of that kernel on adapters without them (needs f16 and a fixed subgroup
    /// size); slow, for tests.
    CoopEmulated,
}

/// Whether the f16 kernel with 8 columns per lane can read this weight: Np % 8 == 0 and the
/// weight and its batch stride start on 16-byte boundaries (both counted in vec4 columns).
fn h8_fits(w: &PackedWeight, np4: usize, sb4: usize) -> bool {
    w.f16 && np4.is_multiple_of(2) && (w.offset() / 4).is_multiple_of(2) && sb4.is_multiple_of(2)
}

/// Full description of one matmul dispatch over `batch` independent problems.
#[derive(Clone, Copy)]
pub struct MatmulArgs<'a> {
    pub x: &'a Tensor,
    pub w: &'a PackedWeight,
    pub y: &'a Tensor,
    pub m: usize,
    pub batch: usize,
    /// Row stride of X and Y (elements); batch strides of X, B (in f32), Y.
    pub ldx: usize,
    pub ldy: usize,
    pub sx: usize,
    pub sb: usize,
    pub sy: usize,
    /// Row and batch stride of the residual (batch stride 0 = one residual for every batch).
    pub ldr: usize,
    pub sr: usize,
    pub epi: Epilogue<'a>,
    pub variant: Variant,
}

/// Records Y = act(X·W + b) + R for `args`.
pub fn record(g: &mut Graph, a: &MatmulArgs) -> Result<()> {
    let (k, n) = (a.w.k, a.w.n);
    let np4 = pad4(n) / 4;
    if !a.sb.is_multiple_of(4) || !a.w.offset().is_multiple_of(4) {
        return Err(Error::shape("packed weight offsets must be multiples of 4"));
    }
    let sg = g.gpu.caps.subgroup;
    let variant = match a.variant {
        // GPUs: many invocations per matmul (see matmul_tiled.wgsl); weights there are buffers.
        Variant::Auto
            if g.gpu.kernel_device() != wgpu::DeviceType::Cpu
                && a.w.buffer().is_some()
                && tiled_fits(&g.gpu.limits)
                && !g.gpu.overrides.mm_no_tiled =>
        {
            match a.m {
                1..=16 if !g.gpu.overrides.mm_no_splitk => Variant::SplitK(a.m as u32),
                // Tensor cores where asked for (an X row tile below 17 rows would be mostly padding).
                17.. if g.gpu.caps.coop => Variant::Coop,
                _ => Variant::Tiled(
                    g.gpu
                        .overrides
                        .mm_tiled_rows
                        .unwrap_or_else(|| tiled_rows(a.m)),
                ),
            }
        }
        Variant::Auto => match sg {
            Some(_) if a.m > 8 => Variant::Subgroup,
            // Texture weights (CPU adapters): one row tile of the subgroup kernel (SUBGROUP_MIN_ROWS).
            Some(s) if a.m >= SUBGROUP_MIN_ROWS && s <= 8 && a.w.buffer().is_none() => {
                Variant::Subgroup
            }
            // One row tile of exactly M rows: every padded row costs its X loads and FMAs
            // (M = 5 beams, buffer weights).
            _ => Variant::Portable(a.m.clamp(1, 8) as u32),
        },
        v => v,
    };
    // Checked once here for every kernel path below (buffer or texture weights).
    match variant {
        Variant::Portable(tm) if !(1..=8).contains(&tm) => return Err(Error::shape(format!("portable matmul row tile must be 1 to 8, got {tm}"))),
        Variant::Subgroup | Variant::Subgroup2 | Variant::Subgroup4 if sg.is_none() => return Err(Error::Gpu("subgroup matmul needs a fixed subgroup size".into())),
        Variant::Subgroup4 if a.w.f16 || a.w.buffer().is_some() => return Err(Error::shape("four column groups per lane read f32 weights from a texture")),
        Variant::Tiled(tr) if ![1, 2, 4].contains(&tr) => return Err(Error::shape(format!("tiled matmul rows per invocation must be 1, 2 or 4, got {tr}"))),
        Variant::Tiled(_) if a.w.buffer().is_none() => return Err(Error::shape("the tiled matmul reads weights from a buffer, not a texture")),
        Variant::SplitK(tm) if !(1..=16).contains(&tm) => return Err(Error::shape(format!("split-K matmul rows per workgroup must be 1 to 16, got {tm}"))),
        Variant::SplitK(_) if a.w.buffer().is_none() => return Err(Error::shape("the split-K matmul reads weights from a buffer, not a texture")),
        Variant::Coop if !g.gpu.caps.coop => return Err(Error::Gpu("the cooperative-matrix matmul needs 16x16x16 f16 cooperative matrices, asked for with `mm_coop` (`moto bench --force mm-coop`; see `moto info`)".into())),
        Variant::CoopEmulated if !g.gpu.caps.f16 || sg.is_none_or(|s| ![8, 16, 32, 64].contains(&s)) => return Err(Error::Gpu("the emulated cooperative-matrix matmul needs SHADER_F16 and a fixed subgroup size of 8 to 64".into())),
        Variant::Coop | Variant::CoopEmulated if a.w.buffer().is_none() => return Err(Error::shape("the cooperative-matrix matmul reads weights from a buffer, not a texture")),
        _ => {}
    }
    let (ldr, r_off, sr) = match a.epi.residual {
        Some(r) => (a.ldr, r.offset, a.sr),
        None => (0, 0, 0),
    };
    let words = [
        u32_of(a.m, "M")?,
        u32_of(k, "K")?,
        u32_of(n, "N")?,
        u32_of(np4, "N/4")?,
        u32_of(a.sx, "batch stride")?,
        u32_of(a.sb / 4, "batch stride")?,
        u32_of(a.sy, "batch stride")?,
        u32_of(sr, "batch stride")?,
        u32_of(a.x.offset, "offset")?,
        u32_of(a.w.offset() / 4, "offset")?,
        u32_of(a.y.offset, "offset")?,
        u32_of(r_off, "offset")?,
        u32_of(a.ldx, "row stride")?,
        u32_of(a.ldy, "row stride")?,
        u32_of(ldr, "row stride")?,
        a.w.bias.as_ref().map_or(0, |b| (b.offset / 4) as u32),
        (a.epi.act == Some(Act::Relu)) as u32, // other activations are the ACT specialization
        a.w.bias.is_some() as u32,
        a.epi.residual.is_some() as u32,
        match &a.w.store {
            WeightStore::Texture(_, l) => l.shift,
            WeightStore::Buffer(_) => 0,
        },
    ];
    let xvec = k % 4 == 0
        && a.ldx.is_multiple_of(4)
        && a.x.offset.is_multiple_of(4)
        && (a.batch <= 1 || a.sx.is_multiple_of(4));
    // X loads sit in the inner loop and the activation would run masked for every output
    // whichever is chosen: both are specializations (ReLU, cheap, is not).
    let act = match a.epi.act {
        None | Some(Act::Relu) => 0, // ReLU is the run-time flag above
        Some(act) => act as u32,
    };
    let aligned = |off: usize, ld: usize, stride: usize| {
        off.is_multiple_of(4) && ld.is_multiple_of(4) && (a.batch <= 1 || stride.is_multiple_of(4))
    };
    let yvec = n % 4 == 0
        && aligned(a.y.offset, a.ldy, a.sy)
        && (a.epi.residual.is_none() || aligned(r_off, ldr, sr));
    let consts: [(&'static str, f64); 3] = [
        ("XVEC", xvec as u32 as f64),
        ("ACT", act as f64),
        ("YVEC", yvec as u32 as f64),
    ];
    let bias = a.w.bias.as_ref().map_or(Binding::None, Binding::T);
    let res = a.epi.residual.map_or(Binding::None, Binding::T);
    let b = a.w.buffer().map_or(Binding::None, Binding::T);
    let binds = [
        Binding::T(a.x),
        Binding::T(a.x),
        b,
        bias,
        res,
        Binding::T(a.y),
        res,
        Binding::T(a.y),
    ];
    if let WeightStore::Texture(tex, _) = &a.w.store {
        return record_texture(g, a, variant, &tex.view, &binds, &consts, &words);
    }
    match variant {
        Variant::Subgroup | Variant::Subgroup2 => {
            let Some(sg) = sg else {
                unreachable!("checked above")
            };
            let rpl = rows_per_lane(a.m, sg, max_tile_rows(g.gpu.kernel_device()));
            let tm = (sg * rpl) as usize;
            // Two column groups double the accumulators per lane: lavapipe keeps them in cached
            // stack memory, a GPU in registers (2·32 rows of vec4 would spill).
            let wide_ok = g.gpu.kernel_device() == wgpu::DeviceType::Cpu;
            let ov = g.gpu.overrides;
            let wg = subgroup_workgroup(&g.gpu, sg);
            let two = variant == Variant::Subgroup2
                || (wide_ok && !ov.mm_no_sg2 && column_groups(np4, wg as usize, 2) == 2);
            if wide_ok && h8_fits(a.w, np4, a.sb / 4) && !ov.mm_no_h8 {
                if np4.is_multiple_of(4) && !ov.mm_no_h16 {
                    // 16 columns per lane: a workgroup of one subgroup covers 4·sg vec4 columns;
                    // the row tile is capped for the accumulators (H16_MAX_ROWS).
                    let rpl = rows_per_lane(
                        a.m,
                        sg,
                        H16_MAX_ROWS.min(max_tile_rows(g.gpu.kernel_device())),
                    );
                    let grid = [
                        groups(np4, 4 * sg as usize),
                        groups(a.m, (sg * rpl) as usize),
                        a.batch as u32,
                    ];
                    let kd = KernelDesc {
                        name: "matmul_sg_h16",
                        source: generated("h16", &[sg as u64, rpl as u64], || {
                            subgroup_h16_source(sg, rpl, sg)
                        })?,
                        entry: "main",
                        bindings: BINDINGS,
                    };
                    return g.dispatch(&kd, &consts, &binds, &params(&words), grid);
                }
                // One workgroup covers 2·wg vec4 columns; at 64 invocations 128 where two groups
                // pay off, else 64 (N = 768 would pad by a third).
                let wg = if wg == sg {
                    sg
                } else {
                    (if two { 64 } else { 32 }).max(sg)
                };
                let kd = KernelDesc {
                    name: "matmul_sg_h8",
                    source: generated("h8", &[sg as u64, rpl as u64, wg as u64], || {
                        subgroup_h8_source(sg, rpl, wg)
                    })?,
                    entry: "main",
                    bindings: BINDINGS,
                };
                return g.dispatch(
                    &kd,
                    &consts,
                    &binds,
                    &params(&words),
                    [
                        groups(np4, 2 * wg as usize),
                        groups(a.m, tm),
                        a.batch as u32,
                    ],
                );
            }
            if two {
                let kd = KernelDesc {
                    name: "matmul_sg2",
                    source: generated(
                        "sg2",
                        &[sg as u64, rpl as u64, wg as u64, a.w.f16 as u64],
                        || subgroup_source(2, sg, rpl, wg, a.w.f16),
                    )?,
                    entry: "main",
                    bindings: BINDINGS,
                };
                return g.dispatch(
                    &kd,
                    &consts,
                    &binds,
                    &params(&words),
                    [
                        groups(np4, 2 * wg as usize),
                        groups(a.m, tm),
                        a.batch as u32,
                    ],
                );
            }
            let kd = KernelDesc {
                name: "matmul_sg",
                source: generated(
                    "sg",
                    &[sg as u64, rpl as u64, wg as u64, a.w.f16 as u64],
                    || subgroup_source(1, sg, rpl, wg, a.w.f16),
                )?,
                entry: "main",
                bindings: BINDINGS,
            };
            g.dispatch(
                &kd,
                &consts,
                &binds,
                &params(&words),
                [groups(np4, wg as usize), groups(a.m, tm), a.batch as u32],
            )
        }
        Variant::Tiled(tr) => {
            let kd = KernelDesc {
                name: "matmul_tiled",
                source: generated("tiled", &[tr as u64, a.w.f16 as u64], || {
                    tiled_source(tr, a.w.f16)
                })?,
                entry: "main",
                bindings: BINDINGS,
            };
            g.dispatch(
                &kd,
                &consts,
                &binds,
                &params(&words),
                [
                    groups(np4, 16),
                    groups(a.m, 16 * tr as usize),
                    a.batch as u32,
                ],
            )
        }
        Variant::SplitK(tm) => {
            let kd = KernelDesc {
                name: "matmul_splitk",
                source: generated("splitk", &[tm as u64, a.w.f16 as u64], || {
                    splitk_source(tm, a.w.f16)
                })?,
                entry: "main",
                bindings: BINDINGS,
            };
            g.dispatch(
                &kd,
                &consts,
                &binds,
                &params(&words),
                [groups(np4, 8), groups(a.m, tm as usize), a.batch as u32],
            )
        }
        Variant::Coop | Variant::CoopEmulated => {
            let Some(sg) = sg else {
                unreachable!("checked above: both need a fixed subgroup size")
            };
            let f16 = a.w.f16;
            let (name, source) = if variant == Variant::Coop {
                (
                    "matmul_coop",
                    generated("coop", &[sg as u64, f16 as u64], || coop_source(sg, f16))?,
                )
            } else {
                (
                    "matmul_coop_emulated",
                    generated("coop-emu", &[sg as u64, f16 as u64], || {
                        coop_emulated_source(sg, f16)
                    })?,
                )
            };
            let kd = KernelDesc {
                name,
                source,
                entry: "main",
                bindings: BINDINGS,
            };
            g.dispatch(
                &kd,
                &consts,
                &binds,
                &params(&words),
                [groups(np4, 16), groups(a.m, 64), a.batch as u32],
            )
        }
        Variant::Portable(tm) => {
            let kd = KernelDesc {
                name: "matmul",
                source: generated("portable", &[tm as u64, a.w.f16 as u64], || {
                    portable_source(tm, a.w.f16)
                })?,
                entry: "main",
                bindings: BINDINGS,
            };
            g.dispatch(
                &kd,
                &consts,
                &binds,
                &params(&words),
                [groups(np4, 64), groups(a.m, tm as usize), a.batch as u32],
            )
        }
        Variant::Auto | Variant::Subgroup4 => {
            unreachable!("resolved and checked above")
        }
    }
}

/// Records a matmul whose weight is a texture (one matrix): f16 weights run the 8- or
/// 16-column subgroup kernel ([`f16_texture_column_groups`]), f32 weights the f32 subgroup
/// kernels with texture loads, and both run matmul_tex.wgsl for the portable variant (1–8 row
/// tiles).
fn record_texture(
    g: &mut Graph,
    a: &MatmulArgs,
    variant: Variant,
    tex: &wgpu::TextureView,
    binds: &[Binding],
    consts: &[(&'static str, f64)],
    words: &[u32],
) -> Result<()> {
    if a.sb != 0 {
        return Err(Error::shape(
            "a texture weight holds one matrix: its batch stride must be 0",
        ));
    }
    let np4 = pad4(a.w.n) / 4;
    let mut tb = binds.to_vec();
    tb.push(Binding::Tex(tex));
    if let Variant::Portable(tm) = variant {
        return record_tex_small(g, a, tm, &tb, consts, words);
    }
    if !a.w.f16 {
        return record_texture_f32(g, a, variant, &tb, consts, words);
    }
    match (variant, g.gpu.caps.subgroup) {
        (Variant::Subgroup | Variant::Subgroup2, Some(sg)) => {
            // 8 f16 columns per lane (matmul_sg_h8) are two column groups, 16 (matmul_sg_h16)
            // four: their row tiles (texture_rows_cap).
            let xtex = x_texture_fits(g, a);
            let cap = max_tile_rows(g.gpu.kernel_device());
            let column_groups = match variant {
                Variant::Subgroup2 => 2,
                _ => f16_texture_column_groups(a.m, np4, sg, xtex, cap),
            };
            let rpl = rows_per_lane(a.m, sg, texture_rows_cap(column_groups, sg, xtex, cap));
            let tile = TextureTile {
                sg,
                rpl,
                wg: sg,
                groups: column_groups,
            };
            if column_groups == 2 {
                record_texture_tile(
                    g,
                    a,
                    tile,
                    tb,
                    consts,
                    words,
                    ("matmul_sg_h8", "h8t"),
                    |reads| subgroup_h8_texture_source(sg, rpl, sg, reads),
                )
            } else {
                record_texture_tile(
                    g,
                    a,
                    tile,
                    tb,
                    consts,
                    words,
                    ("matmul_sg_h16", "h16t"),
                    |reads| subgroup_h16_texture_source(sg, rpl, sg, reads),
                )
            }
        }
        _ => unreachable!("variant resolved and checked by record"),
    }
}

/// `kd` with its generated source (cached under `key`, made by `make` for where X and the
/// residual are read from), bound to `tb`; with a scratch texture `xt`, the source that loads
/// X from it and `xt` bound after the weight; with `rt` too, the epilogue applied directly,
/// the residual read from `rt`, bound after `xt`.
fn with_x_texture<'a>(
    mut kd: KernelDesc,
    mut tb: Vec<Binding<'a>>,
    xt: Option<&'a crate::gpu::TextureWeights>,
    rt: Option<&'a crate::gpu::TextureWeights>,
    key: (&'static str, &[u64]),
    make: impl FnOnce(ScratchReads) -> Result<String>,
) -> Result<(KernelDesc, Vec<Binding<'a>>)> {
    // A fixed-size key: this runs for every recorded matmul.
    let n = key.1.len();
    let mut args = [0u64; 5];
    args[..n].copy_from_slice(key.1);
    let rt = rt.filter(|_| xt.is_some());
    args[n] = xt.is_some() as u64 + rt.is_some() as u64;
    kd.source = generated(key.0, &args[..=n], || {
        make(ScratchReads {
            x: xt.is_some(),
            residual: rt.is_some(),
        })
    })?;
    if let Some(t) = xt {
        kd.bindings = BINDINGS_XTEX;
        tb.push(Binding::Tex(&t.view));
    }
    if let Some(t) = rt {
        kd.bindings = BINDINGS_XRTEX;
        tb.push(Binding::Tex(&t.view));
    }
    Ok((kd, tb))
}

/// The small-M kernel (matmul_tex.wgsl) for a texture weight, f16 or f32, `tm` rows per
/// invocation, in workgroups of 8 invocations (64 columns) or one subgroup where it is wider:
/// lavapipe runs a workgroup on one thread, and N = 768 then splits into 12 of them (6 at
/// 16-lane subgroups, where a workgroup of 8 would leave half of each vector idle and X
/// unshared).
fn record_tex_small(
    g: &mut Graph,
    a: &MatmulArgs,
    tm: u32,
    tb: &[Binding],
    consts: &[(&'static str, f64)],
    words: &[u32],
) -> Result<()> {
    // X is shared within a subgroup, so a workgroup is whole subgroups (sizes are powers of 2).
    let sg = g.gpu.caps.subgroup.unwrap_or(0);
    let wg = sg.max(8);
    let f16 = a.w.f16;
    let kd = KernelDesc {
        name: "matmul_tex",
        source: generated(
            "tex",
            &[tm as u64, wg as u64, sg as u64, f16 as u64],
            || portable_tex_source(tm, wg, sg, f16),
        )?,
        entry: "main",
        bindings: BINDINGS_TEX,
    };
    g.dispatch(
        &kd,
        consts,
        tb,
        &params(words),
        [
            groups(pad4(a.w.n) / 4, 2 * wg as usize),
            groups(a.m, tm as usize),
            a.batch as u32,
        ],
    )
}

/// [`record_texture`] for f32 weights at subgroup row tiles: the subgroup kernels (two column
/// groups where they pay off), loading B with texel fetches.
fn record_texture_f32(
    g: &mut Graph,
    a: &MatmulArgs,
    variant: Variant,
    tb: &[Binding],
    consts: &[(&'static str, f64)],
    words: &[u32],
) -> Result<()> {
    let np4 = pad4(a.w.n) / 4;
    match (variant, g.gpu.caps.subgroup) {
        (Variant::Subgroup | Variant::Subgroup2 | Variant::Subgroup4, Some(sg)) => {
            let wg = subgroup_workgroup(&g.gpu, sg);
            let ov = g.gpu.overrides;
            let xtex = x_texture_fits(g, a);
            let cap = max_tile_rows(g.gpu.kernel_device());
            let column_groups = match variant {
                Variant::Subgroup4 => 4,
                Variant::Subgroup2 => 2,
                _ if ov.mm_no_sg2 => 1,
                _ => texture_column_groups(
                    a.m,
                    np4,
                    sg,
                    wg,
                    if ov.mm_no_sg4 { 2 } else { 4 },
                    xtex,
                    cap,
                ),
            };
            // By column groups: kernel, source key and source; the row tile by where X comes
            // from (texture_rows_cap).
            let (name, key) = match column_groups {
                4 => ("matmul_sg4", "sg4t"),
                2 => ("matmul_sg2", "sg2t"),
                _ => ("matmul_sg", "sgt"),
            };
            let rpl = rows_per_lane(a.m, sg, texture_rows_cap(column_groups, sg, xtex, cap));
            let tile = TextureTile {
                sg,
                rpl,
                wg,
                groups: column_groups,
            };
            record_texture_tile(
                g,
                a,
                tile,
                tb.to_vec(),
                consts,
                words,
                (name, key),
                |reads| subgroup_texture_source(column_groups as usize, sg, rpl, wg, reads),
            )
        }
        _ => unreachable!("variant resolved and checked by record"),
    }
}

/// The tile of a texture-weight subgroup matmul: subgroup size, rows loaded per lane (row tile
/// sg·rpl), workgroup size and column groups per lane.
#[derive(Clone, Copy)]
struct TextureTile {
    sg: u32,
    rpl: u32,
    wg: u32,
    groups: u32,
}

/// Records the texture-weight subgroup kernel `name` (its source made by `make`, cached under
/// `key` and the tile) for `a` at `tile`, bound to `tb`: its tail rows apart where
/// [`tail_rows`] says so, X and the residual copied into scratch textures where they fit.
#[allow(clippy::too_many_arguments)]
fn record_texture_tile(
    g: &mut Graph,
    a: &MatmulArgs,
    tile: TextureTile,
    tb: Vec<Binding>,
    consts: &[(&'static str, f64)],
    words: &[u32],
    (name, key): (&'static str, &'static str),
    make: impl FnOnce(ScratchReads) -> Result<String>,
) -> Result<()> {
    let TextureTile {
        sg,
        rpl,
        wg,
        groups: column_groups,
    } = tile;
    if let Some(tail) = tail_rows(g, a, (sg * rpl) as usize) {
        return record_tail_apart(g, a, tail);
    }
    let xt = pack_x(g, a)?;
    let rt = pack_residual(g, a, xt.is_some())?;
    let rt = direct_epilogue_texture(g, a, xt.as_deref(), rt.as_deref());
    let kd = KernelDesc {
        name,
        source: "",
        entry: "main",
        bindings: BINDINGS_TEX,
    };
    let (kd, tb) = with_x_texture(
        kd,
        tb,
        xt.as_deref(),
        rt,
        (key, &[sg as u64, rpl as u64, wg as u64]),
        make,
    )?;
    let grid = [
        groups(pad4(a.w.n) / 4, column_groups as usize * wg as usize),
        groups(a.m, (sg * rpl) as usize),
        a.batch as u32,
    ];
    g.dispatch(&kd, consts, &tb, &params(words), grid)
}

/// Rows of `a` past its last whole row tile of `tm` rows to run apart (as any matmul of so few
/// rows: in matmul_tex, or from [`SUBGROUP_MIN_ROWS`] rows in one row tile of the subgroup kernel): where
/// they would fill at most half of that tile, so the padding would cost more than the tail's
/// second dispatch. One problem only; `mm_no_tail` turns it off.
fn tail_rows(g: &Graph, a: &MatmulArgs, tm: usize) -> Option<usize> {
    let tail = a.m % tm;
    (a.batch <= 1
        && a.m > tm
        && (1..=(tm / 2).min(8)).contains(&tail)
        && !g.gpu.overrides.mm_no_tail)
        .then_some(tail)
}

/// Records `a` as two matmuls: its first M − `tail` rows, then its last `tail` rows (X, Y and
/// the residual viewed from that row on; a residual of row stride 0 is one row for all).
fn record_tail_apart(g: &mut Graph, a: &MatmulArgs, tail: usize) -> Result<()> {
    let head = a.m - tail;
    record(g, &MatmulArgs { m: head, ..*a })?;
    let x = a.x.offset_view(head * a.ldx, &[tail, a.ldx]);
    let y = a.y.offset_view(head * a.ldy, &[tail, a.ldy]);
    let r = a
        .epi
        .residual
        .map(|r| r.offset_view(head * a.ldr, &[tail, a.ldr]));
    let epi = Epilogue {
        residual: r.as_ref(),
        ..a.epi
    };
    record(
        g,
        &MatmulArgs {
            x: &x,
            y: &y,
            m: tail,
            epi,
            variant: Variant::Auto,
            ..*a
        },
    )
}

/// Y (.., N) = act(X (.., K)·W + b) + R, X contiguous; returns a new pooled tensor.
pub fn matmul(g: &mut Graph, x: &Tensor, w: &PackedWeight, epi: Epilogue) -> Result<Tensor> {
    matmul_variant(g, x, w, epi, Variant::Auto)
}

pub fn matmul_variant(
    g: &mut Graph,
    x: &Tensor,
    w: &PackedWeight,
    epi: Epilogue,
    variant: Variant,
) -> Result<Tensor> {
    if x.dtype != DType::F32 || x.cols() != w.k {
        return Err(Error::shape(format!(
            "matmul: X {:?} does not match weight K = {}",
            x.shape, w.k
        )));
    }
    let m = x.rows();
    let mut shape = x.shape.clone();
    *shape.last_mut().unwrap_or(&mut 0) = w.n;
    if shape.is_empty() {
        shape = vec![w.n];
    }
    if let Some(r) = epi.residual {
        if r.shape != shape {
            return Err(Error::shape(format!(
                "matmul: residual {:?} does not match output {shape:?}",
                r.shape
            )));
        }
    }
    let y = g.gpu.alloc(&shape, DType::F32)?;
    record(
        g,
        &MatmulArgs {
            x,
            w,
            y: &y,
            m,
            batch: 1,
            ldx: w.k,
            ldy: w.n,
            sx: 0,
            sb: 0,
            sy: 0,
            ldr: w.n,
            sr: 0,
            epi,
            variant,
        },
    )?;
    Ok(y)
}
