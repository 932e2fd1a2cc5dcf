//! LayerNorm (ViT eps 1e-12, GPT eps 1e-5) and T5 RMSNorm (eps 1e-6) over the last dim.

use super::{params, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

pub const SOURCE: &str = concat!(include_str!("../../shaders/norm_common.wgsl"), include_str!("../../shaders/norm.wgsl"));
pub const SOURCE_SG: &str = concat!(include_str!("../../shaders/norm_common.wgsl"), include_str!("../../shaders/norm_sg.wgsl"));
const BINDINGS: &[BindKind] = &[BindKind::Read, BindKind::Read, BindKind::Read, BindKind::ReadWrite];
const KERNEL: KernelDesc = KernelDesc { name: "norm", source: SOURCE, entry: "main", bindings: BINDINGS };
const KERNEL_SG: KernelDesc = KernelDesc { name: "norm_sg", source: SOURCE_SG, entry: "main", bindings: BINDINGS };

/// Which norm kernel to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NormKernel {
    /// One row per subgroup where the subgroup size is fixed, else one row per workgroup.
    Auto,
    /// One row per workgroup, reduced in workgroup memory (any adapter).
    Workgroup,
}

/// Workgroups for one-workgroup-per-row kernels: rows beyond 65535 spill into y.
pub(crate) fn row_groups(rows: usize) -> [u32; 3] {
    let x = rows.min(65535) as u32;
    [x, rows.div_ceil(65535) as u32, 1]
}

/// Records LayerNorm (RMSNorm with `rms`) of `x` with the chosen kernel.
pub fn record(g: &mut Graph, x: &Tensor, gamma: &Tensor, beta: Option<&Tensor>, eps: f32, rms: bool, kernel: NormKernel) -> Result<Tensor> {
    let d = x.cols();
    if gamma.numel() != d || beta.is_some_and(|b| b.numel() != d) || x.dtype != DType::F32 {
        return Err(Error::shape(format!("norm: input {:?} vs weight {:?}", x.shape, gamma.shape)));
    }
    let y = g.gpu.alloc(&x.shape, DType::F32)?;
    let rows = x.rows();
    let words = [
        u32_of(rows, "rows")?,
        u32_of(d, "d")?,
        x.offset as u32,
        0,
        d as u32,
        d as u32,
        eps.to_bits(),
        gamma.offset as u32,
        beta.map_or(0, |b| b.offset as u32),
    ];
    let binds = [Binding::T(x), Binding::T(gamma), beta.map_or(Binding::None, Binding::T), Binding::T(&y)];
    let consts = [("RMS", rms as u32 as f64)];
    match (kernel, g.gpu.caps.subgroup) {
        (NormKernel::Auto, Some(sg)) if sg <= 64 => {
            let per = (64 / sg) as usize;
            g.dispatch(&KERNEL_SG, &consts, &[], &binds, &params(&words), row_groups(rows.div_ceil(per)))?
        }
        _ => g.dispatch(&KERNEL, &consts, &[], &binds, &params(&words), row_groups(rows))?,
    }
    Ok(y)
}

/// y = (x − mean)/sqrt(var + eps)·γ + β per row.
pub fn layer_norm(g: &mut Graph, x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f32) -> Result<Tensor> {
    record(g, x, gamma, Some(beta), eps, false, NormKernel::Auto)
}

/// y = x/sqrt(mean(x²) + eps)·γ per row (T5LayerNorm).
pub fn rms_norm(g: &mut Graph, x: &Tensor, gamma: &Tensor, eps: f32) -> Result<Tensor> {
    record(g, x, gamma, None, eps, true, NormKernel::Auto)
}
