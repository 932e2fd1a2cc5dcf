//! Embedding gather: ids → rows of a table.

use super::uniform::Uniform;
use super::{generated, groups, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

const TEMPLATE: &str = include_str!("../../shaders/embed.wgsl");

crate::uniform! {
    /// embed.wgsl's `Params`.
    pub struct EmbedParams {
        pub n: u32, pub d: u32, pub vocab: u32, pub table_off: u32,
        pub ids_off: u32, pub out_off: u32, pub out_ld: u32, pub table_ld: u32,
    }
}
/// Elements each invocation copies (PER in embed.wgsl).
const PER: usize = 4;
const BINDINGS: &[BindKind] = &[BindKind::Read, BindKind::Read, BindKind::ReadWrite];

/// embed.wgsl over f32 elements, or (`vec4`) over vec4 elements (16-byte aligned windows).
pub fn source(vec4: bool) -> Result<String> {
    let elem = if vec4 { "vec4<f32>" } else { "f32" };
    super::template::fill(
        "embed.wgsl",
        TEMPLATE,
        &[("TABLE_ELEM", elem), ("OUT_ELEM", elem)],
    )
}

/// Checks host ids against the table size before anything is dispatched.
pub fn check_ids(ids: &[u32], vocab: usize, what: &str) -> Result<()> {
    if let Some((i, &bad)) = ids.iter().enumerate().find(|(_, &id)| id as usize >= vocab) {
        return Err(Error::input(format!(
            "{what}: id {bad} at position {i} is out of range (valid 0..{})",
            vocab.saturating_sub(1)
        )));
    }
    Ok(())
}

/// out (n, d) = `table[ids]`. `ids` is a u32 tensor on the GPU (host ids: check with [`check_ids`]).
pub fn gather(g: &mut Graph, table: &Tensor, ids: &Tensor) -> Result<Tensor> {
    if table.shape.len() != 2 || ids.dtype != DType::U32 {
        return Err(Error::shape(format!(
            "gather: table {:?}, ids {:?}",
            table.shape, ids.shape
        )));
    }
    let out = g.gpu.alloc(&[ids.numel(), table.shape[1]], DType::F32)?;
    gather_into(g, table, ids, &out)?;
    Ok(out)
}

/// [`gather`] into an existing (n, d) tensor (e.g. to ping-pong between two KV caches).
pub fn gather_into(g: &mut Graph, table: &Tensor, ids: &Tensor, out: &Tensor) -> Result<()> {
    let d = table.shape.get(1).copied().unwrap_or(0);
    gather_window_into(g, table, ids, out, 0..d)
}

/// `out[i, cols] = table[ids[i], cols]` for a (vocab, d) table and an (n, d) output; the other
/// columns of `out` are left as they are (the beams' own KV rows after a prefix they share).
pub fn gather_window_into(
    g: &mut Graph,
    table: &Tensor,
    ids: &Tensor,
    out: &Tensor,
    cols: std::ops::Range<usize>,
) -> Result<()> {
    let n = ids.numel();
    if table.shape.len() != 2
        || ids.dtype != DType::U32
        || out.offset != 0
        || out.numel() != n * table.shape[1]
        || cols.start > cols.end
        || cols.end > table.shape[1]
    {
        return Err(Error::shape(format!(
            "gather: table {:?}, ids {:?} into {:?}, columns {cols:?}",
            table.shape, ids.shape, out.shape
        )));
    }
    let (vocab, d) = (table.shape[0], table.shape[1]);
    if cols.is_empty() || n == 0 {
        return Ok(());
    }
    // Sizes and offsets count elements: f32, or vec4 when the window is 16-byte aligned.
    let e = if [d, cols.start, cols.len(), table.offset]
        .iter()
        .all(|v| v % 4 == 0)
    {
        4
    } else {
        1
    };
    let words = EmbedParams {
        n: u32_of(n, "ids")?,
        d: u32_of(cols.len() / e, "columns")?,
        vocab: vocab as u32,
        table_off: u32_of((table.offset + cols.start) / e, "offset")?,
        ids_off: ids.offset as u32,
        out_off: (cols.start / e) as u32,
        out_ld: (d / e) as u32,
        table_ld: (d / e) as u32,
    };
    let binds = [Binding::T(table), Binding::T(ids), Binding::T(out)];
    let kd = KernelDesc {
        name: "embed",
        source: generated("embed", &[e as u64], || source(e == 4))?,
        entry: "main",
        bindings: BINDINGS,
    };
    g.dispatch(
        &kd,
        &[],
        &binds,
        &words.bytes(),
        [
            groups(cols.len() / e, 64 * PER),
            n.min(65535) as u32,
            n.div_ceil(65535) as u32,
        ],
    )
}
