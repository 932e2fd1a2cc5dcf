//! Elementwise add / scale / broadcast-add and the strided copy behind slice, concat, permute.

use super::u32_of;
use super::uniform::Uniform;
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

pub const SOURCE: &str = include_str!("../../shaders/elementwise.wgsl");
pub const COPY_SOURCE: &str = include_str!("../../shaders/copy.wgsl");
const AXPBY: KernelDesc = KernelDesc {
    name: "axpby",
    source: SOURCE,
    entry: "axpby",
    bindings: &[BindKind::Read, BindKind::Read, BindKind::ReadWrite],
};
const COPY: KernelDesc = KernelDesc {
    name: "copy4d",
    source: COPY_SOURCE,
    entry: "main",
    bindings: &[BindKind::Read, BindKind::ReadWrite],
};

crate::uniform! {
    /// elementwise.wgsl's `AxpbyParams`.
    pub struct AxpbyParams {
        pub n: u32, pub nb: u32, pub a_off: u32, pub b_off: u32,
        pub y_off: u32, pub alpha: f32, pub beta: f32, pub _p0: u32,
    }
}

crate::uniform! {
    /// copy.wgsl's `Params`: the box's sizes, source and destination strides, offsets.
    pub struct CopyParams {
        pub n0: u32, pub n1: u32, pub n2: u32, pub n3: u32,
        pub ss0: u32, pub ss1: u32, pub ss2: u32, pub ss3: u32,
        pub os0: u32, pub os1: u32, pub os2: u32, pub os3: u32,
        pub s_off: u32, pub o_off: u32, pub _p0: u32, pub _p1: u32,
    }
}

/// 1-D workgroups of 256 for n elements, spilling into y beyond the per-dimension limit.
pub(crate) fn flat_groups(n: usize) -> [u32; 3] {
    let wg = n.div_ceil(256);
    [wg.min(65535) as u32, wg.div_ceil(65535) as u32, 1]
}

/// y = alpha·a + beta·b, where b repeats every `b.numel()` elements (so a (N, D) + b (D) adds a
/// row to every row, and a + b with equal shapes is a plain add).
pub fn axpby(g: &mut Graph, alpha: f32, a: &Tensor, beta: f32, b: &Tensor) -> Result<Tensor> {
    let (n, nb) = (a.numel(), b.numel());
    if nb == 0 || n % nb != 0 || a.dtype != DType::F32 || b.dtype != DType::F32 {
        return Err(Error::shape(format!(
            "axpby: {:?} and {:?} do not broadcast",
            a.shape, b.shape
        )));
    }
    let y = g.gpu.alloc(&a.shape, DType::F32)?;
    let words = AxpbyParams {
        n: u32_of(n, "n")?,
        nb: nb as u32,
        a_off: a.offset as u32,
        b_off: b.offset as u32,
        alpha,
        beta,
        ..Default::default()
    };
    g.dispatch(
        &AXPBY,
        &[],
        &[Binding::T(a), Binding::T(b), Binding::T(&y)],
        &words.bytes(),
        flat_groups(n),
    )?;
    Ok(y)
}

pub fn add(g: &mut Graph, a: &Tensor, b: &Tensor) -> Result<Tensor> {
    axpby(g, 1.0, a, 1.0, b)
}

pub fn scale(g: &mut Graph, a: &Tensor, s: f32) -> Result<Tensor> {
    axpby(g, s, a, 0.0, a)
}

/// A strided 4-D box: sizes, source strides and offset, destination strides and offset
/// (elements, relative to each tensor's own offset).
#[derive(Clone, Copy, Debug)]
pub struct CopyBox {
    pub n: [usize; 4],
    pub src_strides: [usize; 4],
    pub src_off: usize,
    pub dst_strides: [usize; 4],
    pub dst_off: usize,
}

/// Copies a strided box of `src` into `dst` (32-bit elements).
pub fn copy_box(g: &mut Graph, src: &Tensor, dst: &Tensor, b: &CopyBox) -> Result<()> {
    let total: usize = b.n.iter().product();
    let last = |s: &[usize; 4], off: usize| {
        off + b
            .n
            .iter()
            .zip(s)
            .map(|(n, s)| n.saturating_sub(1) * s)
            .sum::<usize>()
    };
    if total > 0
        && (last(&b.src_strides, b.src_off) >= src.numel()
            || last(&b.dst_strides, b.dst_off) >= dst.numel())
    {
        return Err(Error::shape(format!(
            "copy: box {b:?} exceeds {:?} or {:?}",
            src.shape, dst.shape
        )));
    }
    let u = |v: &[usize; 4]| v.map(|x| x as u32);
    let ([n0, n1, n2, n3], [ss0, ss1, ss2, ss3], [os0, os1, os2, os3]) =
        (u(&b.n), u(&b.src_strides), u(&b.dst_strides));
    let w = CopyParams {
        n0,
        n1,
        n2,
        n3,
        ss0,
        ss1,
        ss2,
        ss3,
        os0,
        os1,
        os2,
        os3,
        s_off: u32_of(src.offset + b.src_off, "offset")?,
        o_off: u32_of(dst.offset + b.dst_off, "offset")?,
        ..Default::default()
    };
    g.dispatch(
        &COPY,
        &[],
        &[Binding::T(src), Binding::T(dst)],
        &w.bytes(),
        flat_groups(total),
    )
}

/// Rows `start..start+len` of a (rows, cols) tensor, as a new contiguous tensor.
pub fn slice_rows(g: &mut Graph, x: &Tensor, start: usize, len: usize) -> Result<Tensor> {
    let c = x.cols();
    let v = x.rows_view(start, len)?;
    let y = g.gpu.alloc(&[len, c], x.dtype)?;
    copy_box(
        g,
        &v,
        &y,
        &CopyBox {
            n: [1, 1, len, c],
            src_strides: [0, 0, c, 1],
            src_off: 0,
            dst_strides: [0, 0, c, 1],
            dst_off: 0,
        },
    )?;
    Ok(y)
}

/// Concatenates 2-D tensors with equal column counts along rows.
pub fn concat_rows(g: &mut Graph, parts: &[&Tensor]) -> Result<Tensor> {
    let c = parts
        .first()
        .map(|t| t.cols())
        .ok_or_else(|| Error::shape("concat of nothing"))?;
    if parts.iter().any(|t| t.cols() != c) {
        return Err(Error::shape("concat: column counts differ"));
    }
    let rows: usize = parts.iter().map(|t| t.rows()).sum();
    let y = g.gpu.alloc(&[rows, c], parts[0].dtype)?;
    let mut at = 0;
    for t in parts {
        let r = t.rows();
        copy_box(
            g,
            t,
            &y,
            &CopyBox {
                n: [1, 1, r, c],
                src_strides: [0, 0, c, 1],
                src_off: 0,
                dst_strides: [0, 0, c, 1],
                dst_off: at * c,
            },
        )?;
        at += r;
    }
    Ok(y)
}

/// Permutes a 4-D tensor: output dim i is input dim `perm[i]`.
pub fn permute4(g: &mut Graph, x: &Tensor, perm: [usize; 4]) -> Result<Tensor> {
    if x.shape.len() != 4 {
        return Err(Error::shape(format!(
            "permute4 needs a 4-D tensor, got {:?}",
            x.shape
        )));
    }
    let s = &x.shape;
    let in_strides = [s[1] * s[2] * s[3], s[2] * s[3], s[3], 1];
    let out_shape: Vec<usize> = perm.iter().map(|&p| s[p]).collect();
    let out_strides = [
        out_shape[1] * out_shape[2] * out_shape[3],
        out_shape[2] * out_shape[3],
        out_shape[3],
        1,
    ];
    let y = g.gpu.alloc(&out_shape, x.dtype)?;
    // Walk the input box; write each element to its permuted place.
    let mut dst = [0; 4];
    for (i, &p) in perm.iter().enumerate() {
        dst[p] = out_strides[i];
    }
    copy_box(
        g,
        x,
        &y,
        &CopyBox {
            n: [s[0], s[1], s[2], s[3]],
            src_strides: in_strides,
            src_off: 0,
            dst_strides: dst,
            dst_off: 0,
        },
    )?;
    Ok(y)
}
