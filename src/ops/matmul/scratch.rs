//! Scratch textures of a matmul: X and the residual copied into textures, where lavapipe
//! fetches a texel as one 16-byte load per lane (see gpu/scratch.rs).

use super::{pad4, MatmulArgs};
use crate::error::Result;
use crate::gpu::{BindKind, Binding, Graph, KernelDesc, Tensor};
use crate::ops::uniform::Uniform;
use crate::ops::{groups, u32_of};

pub const PACK_X: KernelDesc = KernelDesc {
    name: "pack_x",
    source: include_str!("../../../shaders/pack_x.wgsl"),
    entry: "main",
    bindings: &[BindKind::Read, BindKind::Read, BindKind::TextureWriteU32],
};

crate::uniform! {
    /// pack_x.wgsl's `Params`.
    pub struct PackXParams {
        pub m: u32, pub k: u32, pub kp4: u32, pub ldx: u32,
        pub x_off: u32, pub _p0: u32, pub _p1: u32, pub _p2: u32,
    }
}

/// Copies a matmul's residual `r` (M rows of N values) into a scratch texture of its own,
/// texel (c, row) = R[row, 4c .. 4c + 3], zero past N, for a kernel that reads X from a
/// texture and applies its epilogue to its accumulators (the plan's `ScratchReads`). A queue
/// copy where the rows are whole texels 256 bytes apart, else pack_x.wgsl.
pub(super) fn pack_residual(
    g: &mut Graph,
    a: &MatmulArgs,
    r: &Tensor,
) -> Result<std::sync::Arc<crate::gpu::TextureWeights>> {
    let np4 = pad4(a.w.n) / 4;
    let t = g
        .gpu
        .scratch_texture_for(crate::gpu::Scratch::Residual, np4, a.m)?;
    fill_scratch(g, r, a.m, a.w.n, a.ldr, &t)?;
    Ok(t)
}

/// Whether rows of `cols` f32 `ld` apart go into a texture by queue copies (whole texels,
/// rows of 256-byte multiples; not with `mm_pack_x`), the row offsets then multiples of 4.
pub(crate) fn queue_copies(g: &Graph, cols: usize, ld: usize) -> bool {
    cols.is_multiple_of(4)
        && ld >= cols
        && (4 * ld).is_multiple_of(256)
        && !g.gpu.overrides.mm_pack_x
}

/// Copies `rows` rows of `cols` values of `src` (row stride `ld`, from the tensor's offset) into
/// the scratch texture `t`, texel (c, row) = values 4c .. 4c + 3, zero past `cols`: by the queue
/// where the rows are whole texels 256 bytes apart (a memcpy on lavapipe; the compute pass is
/// split there), else by pack_x.wgsl (`mm_pack_x`: always).
pub(crate) fn fill_scratch(
    g: &mut Graph,
    src: &Tensor,
    rows: usize,
    cols: usize,
    ld: usize,
    t: &crate::gpu::TextureWeights,
) -> Result<()> {
    let width = pad4(cols) / 4;
    let row_bytes = 4 * ld;
    // A row stride below the row (0: one row for every row) is pack_x.wgsl's too.
    if queue_copies(g, cols, ld) && src.offset.is_multiple_of(4) {
        return g.copy_to_texture(
            src,
            u32_of(row_bytes, "row stride")?,
            t,
            width as u32,
            u32_of(rows, "rows")?,
            0,
        );
    }
    let words = PackXParams {
        m: u32_of(rows, "rows")?,
        k: u32_of(cols, "columns")?,
        kp4: width as u32,
        ldx: u32_of(ld, "row stride")?,
        x_off: u32_of(src.offset, "offset")?,
        ..Default::default()
    };
    let xvec = (cols.is_multiple_of(4) && ld.is_multiple_of(4) && src.offset.is_multiple_of(4))
        as u32 as f64;
    g.dispatch(
        &PACK_X,
        &[("XVEC", xvec)],
        &[Binding::T(src), Binding::T(src), Binding::Tex(&t.view)],
        &words.bytes(),
        [groups(width, 64), rows as u32, 1],
    )
}

/// Copies X into a scratch texture for a subgroup kernel that reads its weight from a
/// texture, where the plan reads X from one (one problem, M rows and K/4 texels within the
/// texture limit, not turned off with `mm_no_xtex`): see gpu/scratch.rs for why. Rows of whole texels
/// 256-byte aligned are copied by the queue (a memcpy on lavapipe; the compute pass is split
/// there), other X by pack_x.wgsl, which pads K with zeros (`mm_pack_x`: always). The copy
/// is the faster of the two in single matmuls; it splits the compute pass, which costs some
/// host time.
pub(super) fn pack_x(
    g: &mut Graph,
    a: &MatmulArgs,
) -> Result<std::sync::Arc<crate::gpu::TextureWeights>> {
    let t = g.gpu.scratch_texture(pad4(a.w.k) / 4, a.m)?;
    fill_scratch(g, a.x, a.m, a.w.k, a.ldx, &t)?;
    Ok(t)
}
