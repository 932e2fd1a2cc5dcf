//! Row softmax, log-softmax and argmax (of the softmax probabilities, first index on ties).

use super::norm::row_groups;
use super::u32_of;
use super::uniform::Uniform;
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

pub const SOURCE: &str = concat!(
    include_str!("../../shaders/workgroup_sum.wgsl"),
    include_str!("../../shaders/softmax.wgsl")
);
const KERNEL: KernelDesc = KernelDesc {
    name: "softmax",
    source: SOURCE,
    entry: "main",
    bindings: &[BindKind::Read, BindKind::ReadWrite, BindKind::ReadWrite],
};

crate::uniform! {
    /// softmax.wgsl's `Params`.
    pub struct SoftmaxParams {
        pub rows: u32, pub n: u32, pub x_off: u32, pub y_off: u32,
        pub ldx: u32, pub ldy: u32, pub ids_off: u32, pub _p0: u32,
    }
}

fn record(g: &mut Graph, x: &Tensor, mode: u32) -> Result<Tensor> {
    if x.dtype != DType::F32 || x.cols() == 0 {
        return Err(Error::shape(format!("softmax: bad input {:?}", x.shape)));
    }
    let (rows, n) = (x.rows(), x.cols());
    let out = if mode == 2 {
        g.gpu.alloc(
            &x.shape[..x.shape.len() - 1]
                .iter()
                .copied()
                .chain([1])
                .collect::<Vec<_>>(),
            DType::U32,
        )?
    } else {
        g.gpu.alloc(&x.shape, DType::F32)?
    };
    let words = SoftmaxParams {
        rows: u32_of(rows, "rows")?,
        n: u32_of(n, "n")?,
        x_off: x.offset as u32,
        ldx: n as u32,
        ldy: n as u32,
        ..Default::default()
    };
    let binds = if mode == 2 {
        [Binding::T(x), Binding::None, Binding::T(&out)]
    } else {
        [Binding::T(x), Binding::T(&out), Binding::None]
    };
    g.dispatch(
        &KERNEL,
        &[("MODE", mode as f64)],
        &binds,
        &words.bytes(),
        row_groups(rows),
    )?;
    Ok(out)
}

pub fn softmax(g: &mut Graph, x: &Tensor) -> Result<Tensor> {
    record(g, x, 0)
}

pub fn log_softmax(g: &mut Graph, x: &Tensor) -> Result<Tensor> {
    record(g, x, 1)
}

/// Index of the largest probability per row, as u32 of shape (.., 1).
pub fn argmax(g: &mut Graph, x: &Tensor) -> Result<Tensor> {
    record(g, x, 2)
}
