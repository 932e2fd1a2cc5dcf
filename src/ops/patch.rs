//! Patch embedding (P×P stride-P Conv2d as im2col + matmul) and pixel shuffle.

use super::elementwise::flat_groups;
use super::uniform::Uniform;
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

crate::uniform! {
    /// patch.wgsl's `Params`, shared by im2col and the pixel shuffle.
    pub struct PatchParams {
        pub b: u32, pub c: u32, pub gh: u32, pub gw: u32,
        pub ps: u32, pub src_off: u32, pub dst_off: u32, pub _p0: u32,
    }
}

pub const SOURCE: &str = include_str!("../../shaders/patch.wgsl");
const BINDS: &[BindKind] = &[BindKind::Read, BindKind::ReadWrite];
const IM2COL: KernelDesc = KernelDesc {
    name: "im2col",
    source: SOURCE,
    entry: "im2col",
    bindings: BINDS,
};
const SHUFFLE: KernelDesc = KernelDesc {
    name: "pixel_shuffle",
    source: SOURCE,
    entry: "pixel_shuffle",
    bindings: BINDS,
};

/// Image (B, C, H, W) → patches (B·(H/P)·(W/P), C·P·P) in Conv2d weight order [c, kh, kw].
pub fn im2col(g: &mut Graph, img: &Tensor, patch: usize) -> Result<Tensor> {
    let s = &img.shape;
    if s.len() != 4 || patch == 0 || !s[2].is_multiple_of(patch) || !s[3].is_multiple_of(patch) {
        return Err(Error::shape(format!(
            "im2col: image {s:?} is not (B, C, H, W) with H, W multiples of {patch}"
        )));
    }
    let (b, c, gh, gw) = (s[0], s[1], s[2] / patch, s[3] / patch);
    let out = g.gpu.alloc(&[b * gh * gw, c * patch * patch], DType::F32)?;
    let words = PatchParams {
        b: b as u32,
        c: c as u32,
        gh: gh as u32,
        gw: gw as u32,
        ps: patch as u32,
        src_off: img.offset as u32,
        ..Default::default()
    };
    g.dispatch(
        &IM2COL,
        &[],
        &[Binding::T(img), Binding::T(&out)],
        &words.bytes(),
        flat_groups(out.numel()),
    )?;
    Ok(out)
}

/// Conv output tokens (B, gh·gw, C·r·r) → image (B, C, gh·r, gw·r), torch PixelShuffle(r).
pub fn pixel_shuffle(
    g: &mut Graph,
    y: &Tensor,
    batch: usize,
    channels: usize,
    gh: usize,
    gw: usize,
    r: usize,
) -> Result<Tensor> {
    if y.numel() != batch * gh * gw * channels * r * r {
        return Err(Error::shape(format!(
            "pixel_shuffle: {:?} is not ({batch}, {gh}x{gw}, {channels}x{r}x{r})",
            y.shape
        )));
    }
    let out = g
        .gpu
        .alloc(&[batch, channels, gh * r, gw * r], DType::F32)?;
    let words = PatchParams {
        b: batch as u32,
        c: channels as u32,
        gh: gh as u32,
        gw: gw as u32,
        ps: r as u32,
        src_off: y.offset as u32,
        ..Default::default()
    };
    g.dispatch(
        &SHUFFLE,
        &[],
        &[Binding::T(y), Binding::T(&out)],
        &words.bytes(),
        flat_groups(out.numel()),
    )?;
    Ok(out)
}
