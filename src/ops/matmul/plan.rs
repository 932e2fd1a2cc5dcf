//! The matmul's plan: which kernel runs a problem, as a pure function of the problem (its
//! shape and how its operands are stored), the device's profile and the choices forced for
//! an A/B. The [`MatmulSpec`] it returns names the kernel, its tile and its specialization;
//! it is the source's cache key, builds the kernel's source, and prints as a readable name.
//! `record` (mod.rs) executes a plan: it copies X and the residual into scratch textures
//! where the spec reads them from there, and dispatches.

use super::source::*;
use super::tiles::*;
use super::{pad4, Variant};
use crate::error::{Error, Result};
use crate::gpu::{BindKind, DeviceProfile, Family, KernelOverrides};

/// What the plan needs to know of one matmul dispatch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Problem {
    pub m: usize,
    pub k: usize,
    pub n: usize,
    pub batch: usize,
    /// f16 weights (else f32).
    pub f16: bool,
    /// The weight is a texture (CPU adapters), else a buffer.
    pub texture: bool,
    /// f16 buffer weights can be read 8 columns per 16-byte load (Np % 8 == 0, 16-byte
    /// aligned offset and batch stride).
    pub h8_fits: bool,
    pub residual: bool,
    /// Batch stride of the weight (0: one matrix for every problem; a texture holds one).
    pub weight_stride: usize,
    /// The kernel asked for (`Variant::Auto`: the plan's choice).
    pub variant: Variant,
}

/// The kernel of a [`MatmulSpec`] and its tile.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Kernel {
    /// matmul.wgsl: `tm` rows per invocation.
    Portable { tm: u32 },
    /// matmul_tiled.wgsl: tiles of 16·`tr` rows × 64 columns.
    Tiled { tr: u32 },
    /// matmul_splitk.wgsl: `tm` rows per workgroup, K split over 32 slices.
    SplitK { tm: u32 },
    /// matmul_coop.wgsl on `sg`-lane subgroups (`emulated`: without cooperative matrices).
    Coop { sg: u32, emulated: bool },
    /// matmul_sg.wgsl, weights in a buffer: `groups` vec4 columns per lane, `rpl` rows per lane.
    Subgroup {
        groups: u32,
        sg: u32,
        rpl: u32,
        wg: u32,
    },
    /// matmul_sg_h8.wgsl, f16 weights in a buffer, 8 columns per lane.
    H8 { sg: u32, rpl: u32, wg: u32 },
    /// matmul_sg_h16.wgsl, f16 weights in a buffer, 16 columns per lane.
    H16 { sg: u32, rpl: u32 },
    /// matmul_tex.wgsl, texture weights at 1–8 rows: `tm` rows per invocation.
    Tex { tm: u32, wg: u32, sg: u32 },
    /// matmul_sg.wgsl reading f32 weights from a texture.
    SubgroupTex {
        groups: u32,
        sg: u32,
        rpl: u32,
        wg: u32,
        reads: ScratchReads,
    },
    /// matmul_sg_h8.wgsl / matmul_sg_h16.wgsl reading f16 weights from a texture.
    H8Tex {
        sg: u32,
        rpl: u32,
        reads: ScratchReads,
    },
    H16Tex {
        sg: u32,
        rpl: u32,
        reads: ScratchReads,
    },
}

/// One planned matmul kernel: the kernel and its tile, the weights' precision, and the
/// override constants (aligned X rows, aligned Y and residual rows, the activation).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct MatmulSpec {
    pub kernel: Kernel,
    pub f16: bool,
}

/// A plan: the spec, or the problem split where its last row tile would be mostly padding
/// (`head` rows in one dispatch, the rest in another, each planned again).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Plan {
    Run(MatmulSpec),
    SplitRows { head: usize },
}

const B: BindKind = BindKind::Read;
const W: BindKind = BindKind::ReadWrite;
const T: BindKind = BindKind::TextureU32;
/// X (f32 and vec4 views), B, bias, residual, Y, residual (vec4), Y (vec4).
const BINDINGS: &[BindKind] = &[B, B, B, B, B, W, B, W];
/// BINDINGS and the weight's texture, X's and the residual's scratch textures.
const BINDINGS_TEX: &[BindKind] = &[B, B, B, B, B, W, B, W, T];
const BINDINGS_XTEX: &[BindKind] = &[B, B, B, B, B, W, B, W, T, T];
const BINDINGS_XRTEX: &[BindKind] = &[B, B, B, B, B, W, B, W, T, T, T];

impl MatmulSpec {
    /// [`MatmulSpec::source`], built once per spec and kept for the whole program (the
    /// pipeline cache holds `&'static str` sources).
    pub fn cached_source(&self) -> Result<&'static str> {
        use std::collections::HashMap;
        use std::sync::{Mutex, OnceLock};
        static CACHE: OnceLock<Mutex<HashMap<MatmulSpec, &'static str>>> = OnceLock::new();
        let mut m = CACHE
            .get_or_init(Default::default)
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if let Some(s) = m.get(self) {
            return Ok(s);
        }
        let s: &'static str = Box::leak(self.source()?.into_boxed_str());
        m.insert(*self, s);
        Ok(s)
    }

    /// The kernel's name (profiles and benchmark tables group by it).
    pub fn name(&self) -> &'static str {
        match self.kernel {
            Kernel::Portable { .. } => "matmul",
            Kernel::Tiled { .. } => "matmul_tiled",
            Kernel::SplitK { .. } => "matmul_splitk",
            Kernel::Coop {
                emulated: false, ..
            } => "matmul_coop",
            Kernel::Coop { emulated: true, .. } => "matmul_coop_emulated",
            Kernel::Subgroup { groups: 1, .. } | Kernel::SubgroupTex { groups: 1, .. } => {
                "matmul_sg"
            }
            Kernel::Subgroup { groups: 2, .. } | Kernel::SubgroupTex { groups: 2, .. } => {
                "matmul_sg2"
            }
            Kernel::Subgroup { .. } | Kernel::SubgroupTex { .. } => "matmul_sg4",
            Kernel::H8 { .. } | Kernel::H8Tex { .. } => "matmul_sg_h8",
            Kernel::H16 { .. } | Kernel::H16Tex { .. } => "matmul_sg_h16",
            Kernel::Tex { .. } => "matmul_tex",
        }
    }

    /// Where the kernel reads X and the residual from.
    pub fn reads(&self) -> ScratchReads {
        match self.kernel {
            Kernel::SubgroupTex { reads, .. }
            | Kernel::H8Tex { reads, .. }
            | Kernel::H16Tex { reads, .. } => reads,
            _ => ScratchReads::default(),
        }
    }

    /// Whether the weight is bound as a texture.
    pub fn texture(&self) -> bool {
        matches!(
            self.kernel,
            Kernel::Tex { .. }
                | Kernel::SubgroupTex { .. }
                | Kernel::H8Tex { .. }
                | Kernel::H16Tex { .. }
        )
    }

    /// The kernel's bindings (the params follow them).
    pub fn bindings(&self) -> &'static [BindKind] {
        match (self.texture(), self.reads()) {
            (false, _) => BINDINGS,
            (true, ScratchReads { x: false, .. }) => BINDINGS_TEX,
            (
                true,
                ScratchReads {
                    residual: false, ..
                },
            ) => BINDINGS_XTEX,
            _ => BINDINGS_XRTEX,
        }
    }

    /// The kernel's WGSL, as its pipeline compiles it.
    pub fn source(&self) -> Result<String> {
        let f16 = self.f16;
        match self.kernel {
            Kernel::Portable { tm } => portable_source(tm, f16),
            Kernel::Tiled { tr } => tiled_source(tr, f16),
            Kernel::SplitK { tm } => splitk_source(tm, f16),
            Kernel::Coop {
                sg,
                emulated: false,
            } => coop_source(sg, f16),
            Kernel::Coop { sg, emulated: true } => coop_emulated_source(sg, f16),
            Kernel::Subgroup {
                groups,
                sg,
                rpl,
                wg,
            } => subgroup_source(groups as usize, sg, rpl, wg, f16),
            Kernel::H8 { sg, rpl, wg } => subgroup_h8_source(sg, rpl, wg),
            Kernel::H16 { sg, rpl } => subgroup_h16_source(sg, rpl, sg),
            Kernel::Tex { tm, wg, sg } => portable_tex_source(tm, wg, sg, f16),
            Kernel::SubgroupTex {
                groups,
                sg,
                rpl,
                wg,
                reads,
            } => subgroup_texture_source(groups as usize, sg, rpl, wg, reads),
            Kernel::H8Tex { sg, rpl, reads } => subgroup_h8_texture_source(sg, rpl, sg, reads),
            Kernel::H16Tex { sg, rpl, reads } => subgroup_h16_texture_source(sg, rpl, sg, reads),
        }
    }

    /// Workgroups for `m` rows, N/4 = `np4` vec4 columns and `batch` problems.
    pub fn grid(&self, m: usize, np4: usize, batch: usize) -> [u32; 3] {
        let g = |n: usize, per: usize| n.div_ceil(per) as u32;
        let (cols, rows) = match self.kernel {
            Kernel::Portable { tm } => (64, tm as usize),
            Kernel::Tiled { tr } => (16, 16 * tr as usize),
            Kernel::SplitK { tm } => (8, tm as usize),
            Kernel::Coop { .. } => (16, 64),
            Kernel::Subgroup {
                groups,
                sg,
                rpl,
                wg,
            }
            | Kernel::SubgroupTex {
                groups,
                sg,
                rpl,
                wg,
                ..
            } => ((groups * wg) as usize, (sg * rpl) as usize),
            Kernel::H8 { sg, rpl, wg } => ((2 * wg) as usize, (sg * rpl) as usize),
            Kernel::H16 { sg, rpl } => ((4 * sg) as usize, (sg * rpl) as usize),
            Kernel::Tex { tm, wg, .. } => ((2 * wg) as usize, tm as usize),
            Kernel::H8Tex { sg, rpl, .. } => ((2 * sg) as usize, (sg * rpl) as usize),
            Kernel::H16Tex { sg, rpl, .. } => ((4 * sg) as usize, (sg * rpl) as usize),
        };
        [g(np4, cols), g(m, rows), batch as u32]
    }
}

/// Workgroup size of the subgroup matmuls: one subgroup on CPU adapters, where a workgroup runs
/// on one thread with its subgroups one after another, so a smaller workgroup only cuts the
/// columns finer (more workgroups to share out between threads, less padding of N); 64
/// invocations on GPUs.
pub fn subgroup_workgroup(dev: &DeviceProfile, ov: &KernelOverrides, sg: u32) -> u32 {
    if dev.family == Family::Cpu && !ov.mm_wg64 {
        sg
    } else {
        64.max(sg)
    }
}

/// Whether the tiled kernel fits the device: 256 invocations and 16 KiB of workgroup memory.
fn tiled_fits(dev: &DeviceProfile) -> bool {
    dev.max_invocations >= 256
        && dev.max_workgroup_x >= 256
        && dev.max_workgroup_storage >= 16 * 1024
}

fn device_type(dev: &DeviceProfile) -> wgpu::DeviceType {
    match dev.family {
        Family::Cpu => wgpu::DeviceType::Cpu,
        Family::Gpu => wgpu::DeviceType::DiscreteGpu,
    }
}

/// The variant `p` runs: `p.variant`, or for `Variant::Auto` the plan's choice.
fn resolve(p: &Problem, dev: &DeviceProfile, ov: &KernelOverrides) -> Variant {
    match p.variant {
        // GPUs: many invocations per matmul (see matmul_tiled.wgsl); weights there are buffers.
        Variant::Auto
            if dev.family == Family::Gpu && !p.texture && tiled_fits(dev) && !ov.mm_no_tiled =>
        {
            match p.m {
                1..=16 if !ov.mm_no_splitk => Variant::SplitK(p.m as u32),
                // Tensor cores where asked for (an X row tile below 17 rows would be mostly padding).
                17.. if dev.coop => Variant::Coop,
                _ => Variant::Tiled(ov.mm_tiled_rows.unwrap_or_else(|| tiled_rows(p.m))),
            }
        }
        Variant::Auto => match dev.subgroup {
            Some(_) if p.m > 8 => Variant::Subgroup,
            // Texture weights (CPU adapters): one row tile of the subgroup kernel.
            Some(s) if p.m >= SUBGROUP_MIN_ROWS && s <= 8 && p.texture => Variant::Subgroup,
            // One row tile of exactly M rows: every padded row costs its X loads and FMAs.
            _ => Variant::Portable(p.m.clamp(1, 8) as u32),
        },
        v => v,
    }
}

/// Refuses variant `v` where the device or the weight's storage cannot run it.
fn check(v: Variant, p: &Problem, dev: &DeviceProfile) -> Result<()> {
    let sg = dev.subgroup;
    let buffer = !p.texture;
    match v {
        Variant::Portable(tm) if !(1..=8).contains(&tm) => Err(Error::shape(format!("portable matmul row tile must be 1 to 8, got {tm}"))),
        Variant::Subgroup | Variant::Subgroup2 | Variant::Subgroup4 if sg.is_none() => Err(Error::Gpu("subgroup matmul needs a fixed subgroup size".into())),
        Variant::Subgroup4 if p.f16 || buffer => Err(Error::shape("four column groups per lane read f32 weights from a texture")),
        Variant::Tiled(tr) if ![1, 2, 4].contains(&tr) => Err(Error::shape(format!("tiled matmul rows per invocation must be 1, 2 or 4, got {tr}"))),
        Variant::Tiled(_) if !buffer => Err(Error::shape("the tiled matmul reads weights from a buffer, not a texture")),
        Variant::SplitK(tm) if !(1..=16).contains(&tm) => Err(Error::shape(format!("split-K matmul rows per workgroup must be 1 to 16, got {tm}"))),
        Variant::SplitK(_) if !buffer => Err(Error::shape("the split-K matmul reads weights from a buffer, not a texture")),
        Variant::Coop if !dev.coop => Err(Error::Gpu("the cooperative-matrix matmul needs 16x16x16 f16 cooperative matrices, asked for with `mm_coop` (`moto bench --force mm-coop`; see `moto info`)".into())),
        Variant::CoopEmulated if !dev.f16 || sg.is_none_or(|s| ![8, 16, 32, 64].contains(&s)) => Err(Error::Gpu("the emulated cooperative-matrix matmul needs SHADER_F16 and a fixed subgroup size of 8 to 64".into())),
        Variant::Coop | Variant::CoopEmulated if !buffer => Err(Error::shape("the cooperative-matrix matmul reads weights from a buffer, not a texture")),
        _ => Ok(()),
    }
}

/// Where a texture-weight subgroup kernel reads X and the residual from (see
/// ops/matmul/scratch.rs): X from a scratch texture where one problem's X fits one; the
/// residual too, with the epilogue applied to the accumulators, where it fits; without a
/// residual the epilogue is direct wherever X is a texture.
pub fn scratch_reads(p: &Problem, dev: &DeviceProfile, ov: &KernelOverrides) -> ScratchReads {
    let x = !ov.mm_no_xtex && p.batch <= 1 && dev.texture_fits(pad4(p.k) / 4, p.m);
    let residual_fits = x && !ov.mm_no_rtex && dev.texture_fits(pad4(p.n) / 4, p.m);
    ScratchReads {
        x,
        residual: x && !ov.mm_no_rtex && (!p.residual || residual_fits),
    }
}

/// Rows of `p` past its last whole row tile of `tm` rows to run apart: where they would fill
/// at most half of that tile, so the padding would cost more than the tail's second dispatch.
/// One problem only; `mm_no_tail` turns it off.
fn tail_rows(p: &Problem, ov: &KernelOverrides, tm: usize) -> Option<usize> {
    let tail = p.m % tm;
    (p.batch <= 1 && p.m > tm && (1..=(tm / 2).min(8)).contains(&tail) && !ov.mm_no_tail)
        .then_some(tail)
}

/// The plan for `p` on `dev` with the choices `ov` forces.
pub fn plan(p: &Problem, dev: &DeviceProfile, ov: &KernelOverrides) -> Result<Plan> {
    let v = resolve(p, dev, ov);
    check(v, p, dev)?;
    let np4 = pad4(p.n) / 4;
    let f16 = p.f16;
    let run = |kernel| Ok(Plan::Run(MatmulSpec { kernel, f16 }));
    let kind = device_type(dev);
    let cap = max_tile_rows(kind);
    if p.texture {
        if p.weight_stride != 0 {
            return Err(Error::shape(
                "a texture weight holds one matrix: its batch stride must be 0",
            ));
        }
        let sg = dev.subgroup;
        if let Variant::Portable(tm) = v {
            // X is shared within a subgroup, so a workgroup is whole subgroups.
            let sg = sg.unwrap_or(0);
            return run(Kernel::Tex {
                tm,
                wg: sg.max(8),
                sg,
            });
        }
        let Some(sg) = sg else {
            return Err(Error::Gpu(
                "subgroup matmul needs a fixed subgroup size".into(),
            ));
        };
        let reads = scratch_reads(p, dev, ov);
        let xtex = reads.x;
        let (kernel, tm) = if f16 {
            // 8 f16 columns per lane (matmul_sg_h8) are two column groups, 16 (matmul_sg_h16) four.
            let groups = match v {
                Variant::Subgroup2 => 2,
                _ => f16_texture_column_groups(p.m, np4, sg, xtex, cap),
            };
            let rpl = rows_per_lane(p.m, sg, texture_rows_cap(groups, sg, xtex, cap));
            let k = if groups == 2 {
                Kernel::H8Tex { sg, rpl, reads }
            } else {
                Kernel::H16Tex { sg, rpl, reads }
            };
            (k, sg * rpl)
        } else {
            let wg = subgroup_workgroup(dev, ov, sg);
            let groups = match v {
                Variant::Subgroup4 => 4,
                Variant::Subgroup2 => 2,
                _ if ov.mm_no_sg2 => 1,
                _ => texture_column_groups(
                    p.m,
                    np4,
                    sg,
                    wg,
                    if ov.mm_no_sg4 { 2 } else { 4 },
                    xtex,
                    cap,
                ),
            };
            let rpl = rows_per_lane(p.m, sg, texture_rows_cap(groups, sg, xtex, cap));
            (
                Kernel::SubgroupTex {
                    groups,
                    sg,
                    rpl,
                    wg,
                    reads,
                },
                sg * rpl,
            )
        };
        if let Some(tail) = tail_rows(p, ov, tm as usize) {
            return Ok(Plan::SplitRows { head: p.m - tail });
        }
        return run(kernel);
    }
    match v {
        Variant::Subgroup | Variant::Subgroup2 => {
            let Some(sg) = dev.subgroup else {
                return Err(Error::Gpu(
                    "subgroup matmul needs a fixed subgroup size".into(),
                ));
            };
            let rpl = rows_per_lane(p.m, sg, cap);
            // Two column groups double the accumulators per lane: lavapipe keeps them in cached
            // stack memory, a GPU in registers (2·32 rows of vec4 would spill).
            let wide_ok = dev.family == Family::Cpu;
            let wg = subgroup_workgroup(dev, ov, sg);
            let two = v == Variant::Subgroup2
                || (wide_ok && !ov.mm_no_sg2 && column_groups(np4, wg as usize, 2) == 2);
            if wide_ok && f16 && p.h8_fits && !ov.mm_no_h8 {
                if np4.is_multiple_of(4) && !ov.mm_no_h16 {
                    // 16 columns per lane: a workgroup of one subgroup covers 4·sg vec4 columns;
                    // the row tile is capped for the accumulators (H16_MAX_ROWS).
                    let rpl = rows_per_lane(p.m, sg, H16_MAX_ROWS.min(cap));
                    return run(Kernel::H16 { sg, rpl });
                }
                // One workgroup covers 2·wg vec4 columns; at 64 invocations 128 where two groups
                // pay off, else 64 (N = 768 would pad by a third).
                let wg = if wg == sg {
                    sg
                } else {
                    (if two { 64 } else { 32 }).max(sg)
                };
                return run(Kernel::H8 { sg, rpl, wg });
            }
            run(Kernel::Subgroup {
                groups: if two { 2 } else { 1 },
                sg,
                rpl,
                wg,
            })
        }
        Variant::Tiled(tr) => run(Kernel::Tiled { tr }),
        Variant::SplitK(tm) => run(Kernel::SplitK { tm }),
        Variant::Coop | Variant::CoopEmulated => {
            let Some(sg) = dev.subgroup else {
                return Err(Error::Gpu(
                    "the cooperative-matrix matmul needs a fixed subgroup size".into(),
                ));
            };
            run(Kernel::Coop {
                sg,
                emulated: v == Variant::CoopEmulated,
            })
        }
        Variant::Portable(tm) => run(Kernel::Portable { tm }),
        Variant::Subgroup4 | Variant::Auto => Err(Error::shape("resolved and checked above")),
    }
}

/// The models' matmul problems: the widths of the released models' layers (ViT-MAE-L 1024 and
/// 4096, GPT-2 and T5 768, 2304, 3072, the decoder's and M-Former's alike) at the row counts
/// they run (tokens, patches, beams, decoding rows), with f32 and f16 weights, in buffers and
/// (where the device holds weights as textures) textures, with and without a residual.
fn model_problems(dev: &DeviceProfile) -> Vec<Problem> {
    let widths = [
        (768, 768),
        (768, 2304),
        (768, 3072),
        (3072, 768),
        (1024, 1024),
        (1024, 4096),
        (4096, 1024),
    ];
    let rows = [
        1, 2, 3, 5, 8, 12, 16, 17, 20, 32, 49, 196, 197, 233, 237, 403, 2048,
    ];
    let mut out = Vec::new();
    for &(k, n) in &widths {
        for &m in &rows {
            for f16 in [false, true] {
                for texture in [false, true] {
                    if texture && !dev.storage_texture || f16 && !dev.f16 {
                        continue;
                    }
                    for residual in [false, true] {
                        out.push(Problem {
                            m,
                            k,
                            n,
                            batch: 1,
                            f16,
                            texture,
                            h8_fits: true,
                            residual,
                            weight_stride: 0,
                            variant: Variant::Auto,
                        });
                    }
                }
            }
        }
    }
    out
}

/// Every spec the plan returns for the models' problems on `dev` (split rows planned again),
/// in a stable order: what `moto kernels --dump` writes and Tint validates for that device.
pub fn model_specs(dev: &DeviceProfile, ov: &KernelOverrides) -> Vec<MatmulSpec> {
    let mut specs: Vec<MatmulSpec> = Vec::new();
    let mut todo = model_problems(dev);
    while let Some(p) = todo.pop() {
        match plan(&p, dev, ov) {
            Ok(Plan::Run(s)) => {
                if !specs.contains(&s) {
                    specs.push(s);
                }
            }
            Ok(Plan::SplitRows { head }) => {
                todo.push(Problem { m: head, ..p });
                todo.push(Problem {
                    m: p.m - head,
                    variant: Variant::Auto,
                    ..p
                });
            }
            Err(_) => {}
        }
    }
    specs.sort_by_key(|s| format!("{s:?}"));
    specs
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problem(m: usize, k: usize, n: usize, f16: bool, texture: bool) -> Problem {
        Problem {
            m,
            k,
            n,
            batch: 1,
            f16,
            texture,
            h8_fits: true,
            residual: false,
            weight_stride: 0,
            variant: Variant::Auto,
        }
    }

    fn run(p: &Problem, dev: &DeviceProfile, ov: &KernelOverrides) -> Kernel {
        match plan(p, dev, ov).unwrap() {
            Plan::Run(s) => s.kernel,
            other => panic!("{p:?}: {other:?}"),
        }
    }

    #[test]
    fn gpus_run_tiles_split_k_and_tensor_cores_where_asked() {
        let gpu = DeviceProfile::discrete_gpu(32);
        let none = KernelOverrides::default();
        assert_eq!(
            run(&problem(197, 1024, 1024, false, false), &gpu, &none),
            Kernel::Tiled { tr: 4 }
        );
        assert_eq!(
            run(&problem(20, 768, 3072, true, false), &gpu, &none),
            Kernel::Tiled { tr: 2 }
        );
        assert_eq!(
            run(&problem(5, 768, 3072, false, false), &gpu, &none),
            Kernel::SplitK { tm: 5 }
        );
        let coop = DeviceProfile { coop: true, ..gpu };
        assert_eq!(
            run(&problem(197, 1024, 1024, true, false), &coop, &none),
            Kernel::Coop {
                sg: 32,
                emulated: false
            }
        );
        let no_tiled = KernelOverrides {
            mm_no_tiled: true,
            ..none
        };
        assert_eq!(
            run(&problem(197, 1024, 1024, false, false), &gpu, &no_tiled),
            Kernel::Subgroup {
                groups: 1,
                sg: 32,
                rpl: 1,
                wg: 64
            }
        );
        let rows = KernelOverrides {
            mm_tiled_rows: Some(1),
            ..none
        };
        assert_eq!(
            run(&problem(197, 1024, 1024, false, false), &gpu, &rows),
            Kernel::Tiled { tr: 1 }
        );
        // A downlevel adapter without 256-invocation workgroups runs the subgroup kernel.
        let small = DeviceProfile {
            max_invocations: 128,
            ..gpu
        };
        assert!(matches!(
            run(&problem(197, 1024, 1024, false, false), &small, &none),
            Kernel::Subgroup { .. }
        ));
    }

    #[test]
    fn lavapipe_reads_textures_and_runs_tails_apart() {
        let cpu = DeviceProfile::lavapipe(8);
        let none = KernelOverrides::default();
        let xr = ScratchReads {
            x: true,
            residual: true,
        };
        // 197 rows: 16-row tiles and 5 rows apart; the 192 run two column groups at 2 rows.
        assert_eq!(
            plan(&problem(197, 1024, 1024, false, true), &cpu, &none).unwrap(),
            Plan::SplitRows { head: 192 }
        );
        assert_eq!(
            run(&problem(192, 1024, 1024, false, true), &cpu, &none),
            Kernel::SubgroupTex {
                groups: 2,
                sg: 8,
                rpl: 2,
                wg: 8,
                reads: xr
            }
        );
        assert_eq!(
            run(&problem(2, 768, 768, true, true), &cpu, &none),
            Kernel::Tex {
                tm: 2,
                wg: 8,
                sg: 8
            }
        );
        assert!(matches!(
            run(&problem(5, 768, 3072, false, true), &cpu, &none),
            Kernel::SubgroupTex { rpl: 1, .. }
        ));
        // Without the tail split, one dispatch.
        let whole = KernelOverrides {
            mm_no_tail: true,
            ..none
        };
        assert!(matches!(
            run(&problem(197, 1024, 1024, false, true), &cpu, &whole),
            Kernel::SubgroupTex { .. }
        ));
        // X from its buffer: no scratch textures read.
        let no_xtex = KernelOverrides {
            mm_no_xtex: true,
            ..none
        };
        assert_eq!(
            run(
                &problem(197, 1024, 1024, false, true),
                &cpu,
                &KernelOverrides {
                    mm_no_tail: true,
                    ..no_xtex
                }
            ),
            Kernel::SubgroupTex {
                groups: 4,
                sg: 8,
                rpl: 5,
                wg: 8,
                reads: ScratchReads::default()
            }
        );
        // f16 buffer weights: 16 columns per lane.
        assert!(matches!(
            run(&problem(197, 1024, 1024, true, false), &cpu, &none),
            Kernel::H16 { sg: 8, .. }
        ));
    }

    #[test]
    fn what_a_device_or_storage_cannot_run_is_refused() {
        let cpu = DeviceProfile::lavapipe(8);
        let none = KernelOverrides::default();
        let forced = |v| Problem {
            variant: v,
            ..problem(64, 64, 64, false, false)
        };
        for (p, why) in [
            (forced(Variant::Subgroup4), "texture"),
            (forced(Variant::Coop), "cooperative"),
            (forced(Variant::Tiled(3)), "1, 2 or 4"),
            (forced(Variant::SplitK(17)), "1 to 16"),
            (
                Problem {
                    weight_stride: 4,
                    ..problem(64, 64, 64, false, true)
                },
                "one matrix",
            ),
        ] {
            let e = plan(&p, &cpu, &none).unwrap_err().to_string();
            assert!(e.contains(why), "{p:?}: {e}");
        }
        let no_subgroups = DeviceProfile {
            subgroup: None,
            ..cpu
        };
        assert!(plan(&forced(Variant::Subgroup), &no_subgroups, &none).is_err());
        assert_eq!(
            run(&problem(64, 64, 64, false, false), &no_subgroups, &none),
            Kernel::Portable { tm: 8 }
        );
    }

    #[test]
    fn every_model_spec_builds_its_source_and_names_itself() {
        let none = KernelOverrides::default();
        for dev in [
            DeviceProfile::discrete_gpu(32),
            DeviceProfile::discrete_gpu(64),
            DeviceProfile::lavapipe(8),
            DeviceProfile::lavapipe(16),
        ] {
            let specs = model_specs(&dev, &none);
            assert!(specs.len() >= 8, "{dev:?}: {specs:?}");
            for s in &specs {
                let src = s.source().unwrap_or_else(|e| panic!("{s:?}: {e}"));
                assert!(src.contains("fn main("), "{s:?}");
                assert!(format!("{s:?}").contains("kernel"), "{s:?}");
                assert!(s.bindings().len() >= 8);
            }
            let names: Vec<&str> = specs.iter().map(|s| s.name()).collect();
            match dev.family {
                Family::Gpu => assert!(
                    names.contains(&"matmul_tiled") && names.contains(&"matmul_splitk"),
                    "{names:?}"
                ),
                Family::Cpu => assert!(
                    names.contains(&"matmul_sg2") && names.contains(&"matmul_tex"),
                    "{names:?}"
                ),
            }
        }
    }
}
