//! VQ nearest-code lookup: ids, optional distances, chosen codebook rows.

use super::uniform::Uniform;
use super::{groups, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

pub const SOURCE: &str = include_str!("../../shaders/vq.wgsl");
const KERNEL: KernelDesc = KernelDesc {
    name: "vq",
    source: SOURCE,
    entry: "main",
    bindings: &[
        BindKind::Read,
        BindKind::Read,
        BindKind::ReadWrite,
        BindKind::ReadWrite,
        BindKind::ReadWrite,
    ],
};

crate::uniform! {
    /// vq.wgsl's `Params`.
    pub struct VqParams {
        pub m: u32, pub d: u32, pub c: u32, pub z_off: u32,
        pub e_off: u32, pub _p0: u32, pub _p1: u32, pub _p2: u32,
    }
}

pub struct VqOut {
    /// (M) u32 code ids.
    pub ids: Tensor,
    /// (M, C) squared distances when asked for.
    pub dist: Option<Tensor>,
    /// (M, D) codebook rows `E[id]`.
    pub codes: Tensor,
}

/// Nearest code of every row of `z` (M, D) in `codebook` (C, D).
pub fn nearest(g: &mut Graph, z: &Tensor, codebook: &Tensor, with_dist: bool) -> Result<VqOut> {
    if codebook.shape.len() != 2 || z.cols() != codebook.shape[1] {
        return Err(Error::shape(format!(
            "vq: z {:?} vs codebook {:?}",
            z.shape, codebook.shape
        )));
    }
    let (m, d, c) = (z.rows(), z.cols(), codebook.shape[0]);
    let ids = g.gpu.alloc(&[m], DType::U32)?;
    let codes = g.gpu.alloc(&[m, d], DType::F32)?;
    let dist = if with_dist {
        Some(g.gpu.alloc(&[m, c], DType::F32)?)
    } else {
        None
    };
    let words = VqParams {
        m: u32_of(m, "M")?,
        d: d as u32,
        c: c as u32,
        z_off: z.offset as u32,
        e_off: codebook.offset as u32,
        ..Default::default()
    };
    let binds = [
        Binding::T(z),
        Binding::T(codebook),
        dist.as_ref().map_or(Binding::None, Binding::T),
        Binding::T(&ids),
        Binding::T(&codes),
    ];
    g.dispatch(
        &KERNEL,
        &[("HAS_DIST", with_dist as u32 as f64)],
        &binds,
        &words.bytes(),
        [groups(m, 64), 1, 1],
    )?;
    Ok(VqOut { ids, dist, codes })
}
