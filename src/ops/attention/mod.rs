//! Fused multi-head attention (see shaders/attention.wgsl) and the T5 relative-position buckets:
//! the dispatcher; kernel sources in source.rs, tile choices in tiles.rs.

mod source;
mod tiles;

pub use source::*;
pub use tiles::*;

use super::uniform::Uniform;
use super::{generated, groups, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Gpu, Graph, KernelDesc, Tensor};

const BINDINGS: &[BindKind] = &[
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
];
/// The subgroup kernel reading K and V from a texture (attention_tex_rows.wgsl).
const BINDINGS_TEX: &[BindKind] = &[
    BindKind::Read,
    BindKind::TextureU32,
    BindKind::TextureU32,
    BindKind::Read,
    BindKind::Read,
    BindKind::Read,
    BindKind::ReadWrite,
];
crate::uniform! {
    /// attention_common.wgsl's `Params`: Q, K, V and O views (element offset, row stride,
    /// batch stride), the mask, key padding and T5 bias, the shared-prefix length, and where K,
    /// V and Q sit in a texture copy (texel column and row; attention_tex_rows.wgsl).
    pub struct AttentionParams {
        pub nq: u32, pub nk: u32, pub d: u32, pub heads: u32,
        pub q_off: u32, pub q_ld: u32, pub q_bs: u32, pub k_off: u32,
        pub k_ld: u32, pub k_bs: u32, pub v_off: u32, pub v_ld: u32,
        pub v_bs: u32, pub o_off: u32, pub o_ld: u32, pub o_bs: u32,
        pub scale: f32, pub causal_off: i32, pub m_off: u32, pub m_ld: u32,
        pub m_bs: u32, pub pad_off: u32, pub pad_bs: u32, pub rel_nb: u32,
        pub rel_lut_off: u32, pub rel_center: i32, pub kv_shared: u32,
        pub kt_col: u32, pub kt_row: u32, pub vt_col: u32, pub vt_row: u32, pub qt_col: u32, pub qt_row: u32,
        pub _p1: u32, pub _p2: u32, pub _p3: u32,
    }
}

/// Rows of Q, K, V or O inside a tensor: element `off` (relative to the tensor's own offset),
/// row stride `ld`, batch stride `bs`; head h reads channels h·d..h·d+d.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    pub t: &'a Tensor,
    pub off: usize,
    pub ld: usize,
    pub bs: usize,
}

impl<'a> View<'a> {
    /// A contiguous (B, N, H·d) tensor.
    pub fn of(t: &'a Tensor, n: usize) -> Self {
        View {
            t,
            off: 0,
            ld: t.cols(),
            bs: n * t.cols(),
        }
    }
}

/// Mask buffer rows: (B?, Nq, Nk) with row stride `ld` and batch stride `bs` (0 = shared).
#[derive(Clone, Copy, Debug)]
pub enum Mask<'a> {
    /// f32 values added to the scores (−inf or ≤ −1e4 block).
    Additive { t: &'a Tensor, ld: usize, bs: usize },
    /// u32, 0 = blocked, anything else = may attend.
    Keep { t: &'a Tensor, ld: usize, bs: usize },
}

/// T5 relative-position bias: table (buckets, heads) followed by a bucket LUT for k − q.
pub struct RelBias {
    pub t: Tensor,
    pub buckets: usize,
    pub heads: usize,
    /// LUT index of k − q = 0.
    pub center: usize,
}

/// T5 `_relative_position_bucket` evaluated in f32 as torch does.
pub fn t5_bucket(rel: i64, num_buckets: usize, max_distance: usize, bidirectional: bool) -> usize {
    let mut nb = num_buckets as i64;
    let mut bucket = 0i64;
    let mut r = rel;
    if bidirectional {
        nb /= 2;
        if r > 0 {
            bucket += nb;
        }
        r = r.abs();
    } else {
        r = (-r).max(0);
    }
    let max_exact = nb / 2;
    if r < max_exact {
        return (bucket + r) as usize;
    }
    let ratio = (r as f32 / max_exact as f32).ln()
        / ((max_distance as f64 / max_exact as f64).ln() as f32)
        * (nb - max_exact) as f32;
    let large = (max_exact + ratio as i64).min(nb - 1);
    (bucket + large) as usize
}

impl RelBias {
    /// Uploads `table` ((buckets, heads) row-major, i.e. `relative_attention_bias.weight`) with a
    /// bucket LUT covering queries 0..nq and keys 0..nk.
    #[allow(clippy::too_many_arguments)]
    pub fn t5(
        gpu: &Gpu,
        table: &[f32],
        buckets: usize,
        heads: usize,
        max_distance: usize,
        nq: usize,
        nk: usize,
        bidirectional: bool,
    ) -> Result<Self> {
        if table.len() != buckets * heads {
            return Err(Error::shape(format!(
                "relative bias table has {} values, expected {buckets}x{heads}",
                table.len()
            )));
        }
        let center = nq.saturating_sub(1);
        let mut data = table.to_vec();
        for idx in 0..(nq + nk).saturating_sub(1) {
            let rel = idx as i64 - center as i64;
            data.push(f32::from_bits(
                t5_bucket(rel, buckets, max_distance, bidirectional) as u32,
            ));
        }
        let n = data.len();
        Ok(RelBias {
            t: gpu.upload_f32("t5.relative_bias", &data, &[n])?,
            buckets,
            heads,
            center,
        })
    }
}

/// Which attention kernel runs (tests pin each; `Auto` picks the fastest that applies).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttnKernel {
    Auto,
    /// Scalar loads, any head dim.
    Scalar,
    /// vec4 loads, head dim a multiple of 4 with aligned rows.
    Vec4,
    /// vec4 + subgroup broadcast of K/V rows (fixed subgroup size), queries per lane chosen
    /// by shape.
    Subgroup,
    /// [`AttnKernel::Subgroup`] with `queries` per lane (1, 2 or 4) and `keys` per tile (1, 2, 4
    /// or 8).
    SubgroupTile {
        queries: u32,
        keys: u32,
    },
    /// One subgroup per query with the head dim split over its lanes (decoding steps), `keys`
    /// per tile (1, 2, 4 or 8); with `together`, one workgroup serves every sequence (up to
    /// [`DECODE_MAX_TOGETHER`]) and loads each key row of their shared prefix once. Needs what
    /// [`AttnKernel::Subgroup`] needs.
    Decode {
        keys: u32,
        together: bool,
    },
}

pub struct Attention<'a> {
    pub kernel: AttnKernel,
    pub q: View<'a>,
    pub k: View<'a>,
    pub v: View<'a>,
    pub nq: usize,
    pub nk: usize,
    pub heads: usize,
    pub head_dim: usize,
    pub batch: usize,
    pub scale: f32,
    /// Causal masking: query i sees key j iff j ≤ i + offset (offset = position of query 0).
    pub causal: Option<i32>,
    pub mask: Option<Mask<'a>>,
    /// Key keep-vector (B, Nk) u32 with batch stride.
    pub key_keep: Option<(&'a Tensor, usize)>,
    pub rel: Option<&'a RelBias>,
    /// Keys below this are a prefix every sequence shares, read from sequence 0 (beams store
    /// their common prefix once).
    pub shared_keys: usize,
}

impl<'a> Attention<'a> {
    /// Plain attention over contiguous Q, K, V of shape (B, N, H·d).
    pub fn new(
        q: &'a Tensor,
        k: &'a Tensor,
        v: &'a Tensor,
        batch: usize,
        heads: usize,
        scale: f32,
    ) -> Self {
        let nq = q.rows() / batch.max(1);
        let nk = k.rows() / batch.max(1);
        Attention {
            kernel: AttnKernel::Auto,
            q: View::of(q, nq),
            k: View::of(k, nk),
            v: View::of(v, nk),
            nq,
            nk,
            heads,
            head_dim: q.cols() / heads.max(1),
            batch,
            scale,
            causal: None,
            mask: None,
            key_keep: None,
            rel: None,
            shared_keys: 0,
        }
    }
}

impl<'a> Attention<'a> {
    /// Self-attention over a fused projection `qkv` (B·N, 3·H·d) whose rows are [q | k | v],
    /// read in place (as a fused QKV matmul or GPT-2's c_attn writes them).
    pub fn fused_qkv(
        qkv: &'a Tensor,
        batch: usize,
        n: usize,
        heads: usize,
        head_dim: usize,
        scale: f32,
    ) -> Self {
        let w = heads * head_dim;
        let view = |off| View {
            t: qkv,
            off,
            ld: 3 * w,
            bs: n * 3 * w,
        };
        Attention {
            q: view(0),
            k: view(w),
            v: view(2 * w),
            nq: n,
            nk: n,
            head_dim,
            ..Attention::new(qkv, qkv, qkv, batch, heads, scale)
        }
    }
}

/// Writes O (B, Nq, H·d) into `o` viewed by `ov`.
pub fn attention_into(g: &mut Graph, a: &Attention, ov: View) -> Result<()> {
    let d = a.head_dim;
    if d == 0 || a.heads == 0 || a.nk == 0 {
        return Err(Error::shape("attention: empty heads or keys"));
    }
    let maxd = if d <= 64 {
        64
    } else if d <= 128 {
        128
    } else if d <= 256 {
        256
    } else {
        return Err(Error::shape(format!(
            "attention: head dim {d} > 256 is not supported"
        )));
    };
    let (mask_kind, mt, m_ld, m_bs) = match a.mask {
        None => (0u32, None, 0, 0),
        Some(Mask::Additive { t, ld, bs }) => (1, Some(t), ld, bs),
        Some(Mask::Keep { t, ld, bs }) => (2, Some(t), ld, bs),
    };
    let words = AttentionParams {
        nq: u32_of(a.nq, "Nq")?,
        nk: u32_of(a.nk, "Nk")?,
        d: d as u32,
        heads: a.heads as u32,
        q_off: u32_of(a.q.t.offset + a.q.off, "offset")?,
        q_ld: a.q.ld as u32,
        q_bs: a.q.bs as u32,
        k_off: u32_of(a.k.t.offset + a.k.off, "offset")?,
        k_ld: a.k.ld as u32,
        k_bs: a.k.bs as u32,
        v_off: u32_of(a.v.t.offset + a.v.off, "offset")?,
        v_ld: a.v.ld as u32,
        v_bs: a.v.bs as u32,
        o_off: u32_of(ov.t.offset + ov.off, "offset")?,
        o_ld: ov.ld as u32,
        o_bs: ov.bs as u32,
        scale: a.scale,
        causal_off: a.causal.unwrap_or(0),
        m_off: mt.map_or(0, |t| t.offset as u32),
        m_ld: m_ld as u32,
        m_bs: m_bs as u32,
        pad_off: a.key_keep.map_or(0, |(t, _)| t.offset as u32),
        pad_bs: a.key_keep.map_or(0, |(_, bs)| bs as u32),
        rel_nb: a.rel.map_or(0, |r| r.buckets as u32),
        rel_lut_off: a
            .rel
            .map_or(0, |r| (r.t.offset + r.buckets * r.heads) as u32),
        rel_center: a.rel.map_or(0, |r| r.center as i32),
        kv_shared: u32_of(a.shared_keys, "shared keys")?,
        // Set where K, V (and Q) are read from a texture (dispatch_kv).
        ..Default::default()
    };
    if let Some(r) = a.rel {
        if r.heads != a.heads
            || a.nq > r.center + 1
            || r.t.numel() < r.buckets * r.heads + r.center + a.nk
        {
            return Err(Error::shape(
                "attention: relative bias LUT does not cover these lengths",
            ));
        }
    }
    let consts: [(&'static str, f64); 4] = [
        ("CAUSAL", a.causal.is_some() as u32 as f64),
        ("MASK", mask_kind as f64),
        ("PAD", a.key_keep.is_some() as u32 as f64),
        ("REL", a.rel.is_some() as u32 as f64),
    ];
    let binds = [
        Binding::T(a.q.t),
        Binding::T(a.k.t),
        Binding::T(a.v.t),
        mt.map_or(Binding::None, Binding::T),
        a.key_keep.map_or(Binding::None, |(t, _)| Binding::T(t)),
        a.rel.map_or(Binding::None, |r| Binding::T(&r.t)),
        Binding::T(ov.t),
    ];
    // vec4 path when the head dim and every row start are 16-byte aligned.
    let w = &words;
    let aligned = [
        w.q_off, w.q_ld, w.q_bs, w.k_off, w.k_ld, w.k_bs, w.v_off, w.v_ld, w.v_bs, w.o_off, w.o_ld,
        w.o_bs,
    ]
    .iter()
    .all(|v| v % 4 == 0);
    let vec_ok = d.is_multiple_of(4) && d <= 256 && aligned;
    // Queries per lane and keys per tile by shape and device, unless forced (KernelOverrides).
    let (o, device) = (g.gpu.overrides, g.gpu.kernel_device());
    let kv_tex = kv_texture_shape(&g.gpu, a);
    let keys = o
        .attn_kt
        .unwrap_or_else(|| keys_per_tile(a.nk, device, kv_tex.is_some()));
    let tile = AttnKernel::SubgroupTile {
        queries: o.attn_qpl.unwrap_or_else(|| {
            queries_per_lane(
                a.nq,
                g.gpu.caps.subgroup.unwrap_or(1),
                device,
                kv_tex.is_some().then_some(TEXTURE_MAX_QUERIES_PER_LANE),
            )
        }),
        keys,
    };
    let kernel = match (a.kernel, g.gpu.caps.subgroup) {
        (AttnKernel::Auto, Some(_)) if vec_ok && a.nq <= DECODE_MAX_QUERIES => {
            let together = decode_together(a.batch, a.shared_keys, device);
            AttnKernel::Decode {
                keys: o.attn_kt.unwrap_or_else(|| {
                    keys_per_tile(
                        a.nk,
                        device,
                        decode_texture(g, a, kv_tex, together).is_some(),
                    )
                }),
                together,
            }
        }
        (AttnKernel::Auto, Some(_)) if vec_ok => tile,
        (AttnKernel::Auto, _) if vec_ok => AttnKernel::Vec4,
        (AttnKernel::Auto, _) => AttnKernel::Scalar,
        (AttnKernel::Subgroup, _) => tile,
        (k, _) => k,
    };
    let kd = match kernel {
        AttnKernel::SubgroupTile {
            queries: qpl,
            keys: kt,
        } => {
            let sg = g.gpu.caps.subgroup.filter(|_| vec_ok).ok_or_else(|| {
                Error::shape("subgroup attention needs a fixed subgroup size and aligned vec4 rows")
            })?;
            if ![1, 2, 4].contains(&qpl) || ![1, 2, 4, 8].contains(&kt) {
                return Err(Error::shape(format!("subgroup attention runs 1, 2 or 4 queries per lane and 1, 2, 4 or 8 keys per tile, got {qpl} and {kt}")));
            }
            // Every subgroup of a workgroup walks all its keys, so a few queries (T5's 16, say)
            // get as few subgroups as hold them (1, 2 or 4), not 64 lanes mostly walking for nothing.
            let wg = workgroup_size(a.nq, sg, qpl);
            let grid = [
                groups(a.nq, (wg * qpl) as usize),
                a.heads as u32,
                a.batch as u32,
            ];
            let q_tex = kv_tex.is_some() && q_in_kv_rows(a);
            let kv = kv_tex
                .map(|shape| kv_texture(g, a, shape, false, q_tex))
                .transpose()?;
            let rows = match (&kv, q_tex) {
                (Some(_), true) => Rows::QKVTexture,
                (Some(_), false) => Rows::KVTexture,
                _ => Rows::Buffers,
            };
            let key = [
                sg as u64,
                d as u64,
                qpl as u64,
                kt as u64,
                wg as u64,
                rows as u64,
            ];
            let kd = KernelDesc {
                name: "attention_sg",
                source: generated("attention_sg", &key, || {
                    source_sg(sg, (d / 4) as u32, qpl, kt, wg, rows)
                })?,
                entry: "main",
                bindings: BINDINGS,
            };
            return dispatch_kv(g, kd, kv.as_ref(), binds, words, &consts, grid);
        }
        AttnKernel::Decode { keys, together } => {
            let sg = g.gpu.caps.subgroup.filter(|_| vec_ok).ok_or_else(|| {
                Error::shape("decoding attention needs a fixed subgroup size and aligned vec4 rows")
            })?;
            if ![1, 2, 4, 8].contains(&keys) {
                return Err(Error::shape(format!(
                    "decoding attention runs 1, 2, 4 or 8 keys per tile, got {keys}"
                )));
            }
            if together && !(1..=DECODE_MAX_TOGETHER).contains(&a.batch) {
                return Err(Error::shape(format!("decoding attention serves 1 to {DECODE_MAX_TOGETHER} sequences together, got {}", a.batch)));
            }
            let nb = if together { a.batch as u32 } else { 1 };
            let nq = u32::try_from(a.nq)
                .ok()
                .filter(|&n| n <= g.gpu.limits.max_compute_workgroups_per_dimension)
                .ok_or_else(|| Error::shape(format!("decoding attention over {} queries", a.nq)))?;
            let grid = [nq, a.heads as u32, a.batch as u32 / nb];
            let kv = decode_texture(g, a, kv_tex, together)
                .map(|shape| kv_texture(g, a, shape, together, false))
                .transpose()?;
            let key = [
                sg as u64,
                d as u64,
                keys as u64,
                nb as u64,
                kv.is_some() as u64,
            ];
            let kd = KernelDesc {
                name: "attention_dec",
                source: generated("attention_dec", &key, || {
                    source_dec(sg, (d / 4) as u32, keys, nb, kv.is_some())
                })?,
                entry: "main",
                bindings: BINDINGS,
            };
            return dispatch_kv(g, kd, kv.as_ref(), binds, words, &consts, grid);
        }
        AttnKernel::Vec4 if vec_ok => KernelDesc {
            name: "attention4",
            source: generated("attention4", &[d as u64], || source4((d / 4) as u32))?,
            entry: "main",
            bindings: BINDINGS,
        },
        AttnKernel::Vec4 => {
            return Err(Error::shape(
                "vec4 attention needs a head dim that is a multiple of 4 and aligned rows",
            ))
        }
        _ => KernelDesc {
            name: "attention",
            source: generated("attention", &[maxd as u64], || source(maxd))?,
            entry: "main",
            bindings: BINDINGS,
        },
    };
    g.dispatch(
        &kd,
        &consts,
        &binds,
        &words.bytes(),
        [groups(a.nq, 64), a.heads as u32, a.batch as u32],
    )
}

/// Dispatches the subgroup or decoding kernel `kd` (its source made for `kv`): with `kv`, the
/// texture copy of K and V (and maybe Q) and its placement, bound in place of K's and V's buffers.
fn dispatch_kv<'a>(
    g: &mut Graph,
    mut kd: KernelDesc,
    kv: Option<&'a (std::sync::Arc<crate::gpu::TextureWeights>, [u32; 6])>,
    mut binds: [Binding<'a>; 7],
    mut words: AttentionParams,
    consts: &[(&'static str, f64)],
    grid: [u32; 3],
) -> Result<()> {
    if let Some((tex, [kt_col, kt_row, vt_col, vt_row, qt_col, qt_row])) = kv {
        kd.bindings = BINDINGS_TEX;
        binds[1] = Binding::Tex(&tex.view);
        binds[2] = Binding::Tex(&tex.view);
        (words.kt_col, words.kt_row, words.vt_col, words.vt_row) =
            (*kt_col, *kt_row, *vt_col, *vt_row);
        (words.qt_col, words.qt_row) = (*qt_col, *qt_row);
    }
    g.dispatch(&kd, consts, &binds, &words.bytes(), grid)
}

/// On CPU adapters, the shape (texels per row, rows) of the scratch texture that the subgroup
/// kernel reads K and V from: a copy of the tensor holding them, one texel row per tensor row
/// (see attention_tex_rows.wgsl for why). None where K and V are not rows of one tensor with a
/// whole number of rows per sequence, where the texture would pass the adapter's limits, or
/// with `attn_no_tex`: K and V are then read from their buffers.
fn kv_texture_shape(gpu: &Gpu, a: &Attention) -> Option<(usize, usize)> {
    let (k, v, ld) = (a.k, a.v, a.k.ld);
    let same = k.t.buffer() == v.t.buffer() && k.t.offset == v.t.offset && v.ld == ld;
    let whole_rows = ld > 0
        && ld.is_multiple_of(4)
        && k.t.numel().is_multiple_of(ld)
        && (a.batch <= 1 || (k.bs.is_multiple_of(ld) && v.bs.is_multiple_of(ld)));
    let (width, rows) = (ld / 4, k.t.numel() / ld.max(1));
    let on = gpu.kernel_device() == wgpu::DeviceType::Cpu
        && gpu.caps.storage_texture
        && !gpu.overrides.attn_no_tex;
    (on && same && whole_rows && gpu.texture_fits(width, rows)).then_some((width, rows))
}

/// Whether the subgroup kernel can read Q from the texture copy of K and V ([`kv_texture`]):
/// Q in rows of the same tensor (fused QKV projections), a whole number of rows per sequence.
/// lavapipe reads a buffer a lane and a word at a time (see attention_tex_rows.wgsl), so Q
/// from the texture is faster at every query count the models use.
fn q_in_kv_rows(a: &Attention) -> bool {
    let (q, k, ld) = (a.q, a.k, a.k.ld);
    let same_rows = q.t.buffer() == k.t.buffer()
        && q.t.offset == k.t.offset
        && q.ld == ld
        && (a.batch <= 1 || q.bs.is_multiple_of(ld));
    same_rows && q.off / ld + a.batch.saturating_sub(1) * (q.bs / ld) + a.nq <= k.t.numel() / ld
}

/// The texture shape the decoding kernel reads K and V from (see [`kv_texture_shape`]), or None
/// for its buffers. Sequences decoded `together` (beams) read one shared prefix and a few rows
/// of their own: a texture only where those rows can be copied apart ([`kv_rows_apart`]), as a
/// copy of every sequence's rows costs more than it saves. From the texture, greedy and beam
/// KV steps of the released GPT run faster on lavapipe than from buffers.
fn decode_texture(
    g: &Graph,
    a: &Attention,
    kv_tex: Option<(usize, usize)>,
    together: bool,
) -> Option<(usize, usize)> {
    kv_tex.filter(|_| !together || kv_rows_apart(g, a))
}

/// Whether K's and V's rows of each sequence can be queue-copied into a texture apart: rows
/// of 256-byte multiples at 16-byte offsets, K and V in the same rows.
fn kv_rows_apart(g: &Graph, a: &Attention) -> bool {
    let ld = a.k.ld;
    super::matmul::queue_copies(g, ld, ld)
        && a.k.t.offset.is_multiple_of(4)
        && a.k.off / ld == a.v.off / ld
        && a.k.bs == a.v.bs
}

/// Copies the rows of the tensor holding K and V that the kernel reads into a scratch texture
/// of `shape`, each to its own texel row (queue copies where rows are 256-byte multiples, else
/// pack_x.wgsl: matmul::fill_scratch); returns it and the parameters that place K, V and,
/// `with_q` ([`q_in_kv_rows`]), Q in it (the first texel column and row of each). A KV-cache step reads its keys so far, not the
/// cache's every row; sequences decoded `together` (beams, [`kv_rows_apart`]) sequence 0's and
/// then each other sequence's rows past the shared prefix.
fn kv_texture(
    g: &mut Graph,
    a: &Attention,
    (width, rows): (usize, usize),
    together: bool,
    with_q: bool,
) -> Result<(std::sync::Arc<crate::gpu::TextureWeights>, [u32; 6])> {
    let (t, ld) = (a.k.t, a.k.ld);
    let last =
        |view: View, n: usize| view.off / ld + a.batch.saturating_sub(1) * (view.bs / ld) + n;
    let q_last = if with_q { last(a.q, a.nq) } else { 0 };
    let rows = rows.min(last(a.k, a.nk).max(last(a.v, a.nk)).max(q_last));
    let tex = g.gpu.scratch_texture(width, rows)?;
    if together {
        let (first, per_seq) = (a.k.off / ld, a.k.bs / ld);
        for b in 0..a.batch {
            let from = first + b * per_seq + if b == 0 { 0 } else { a.shared_keys.min(a.nk) };
            let n = first + b * per_seq + a.nk - from;
            if n > 0 {
                let src = t.offset_view(from * ld, &[n, ld]);
                g.copy_to_texture(
                    &src,
                    u32_of(4 * ld, "row stride")?,
                    &tex,
                    width as u32,
                    u32_of(n, "rows")?,
                    u32_of(from, "row")?,
                )?;
            }
        }
    } else {
        super::matmul::fill_scratch(g, t, rows, ld, ld, &tex)?;
    }
    let place = |view: View| [((view.off % ld) / 4) as u32, (view.off / ld) as u32];
    let ([kc, kr], [vc, vr]) = (place(a.k), place(a.v));
    let [qc, qr] = if with_q { place(a.q) } else { [0, 0] };
    Ok((tex, [kc, kr, vc, vr, qc, qr]))
}

/// O (B, Nq, H·d) as a new tensor.
pub fn attention(g: &mut Graph, a: &Attention) -> Result<Tensor> {
    let width = a.heads * a.head_dim;
    let o = g.gpu.alloc(&[a.batch, a.nq, width], DType::F32)?;
    attention_into(
        g,
        a,
        View {
            t: &o,
            off: 0,
            ld: width,
            bs: a.nq * width,
        },
    )?;
    Ok(o)
}

#[cfg(test)]
mod tests {
    use super::{decode_together, keys_per_tile, queries_per_lane, t5_bucket, workgroup_size};

    #[test]
    fn queries_per_lane_follow_the_cost_model() {
        let cpu = wgpu::DeviceType::Cpu;
        assert_eq!(
            [1, 8, 9, 16, 17, 50, 100, 197, 403].map(|n| queries_per_lane(n, 8, cpu, None)),
            [1, 1, 2, 2, 4, 4, 4, 4, 4]
        );
        assert_eq!(
            [1, 8, 9, 16, 17, 403].map(|n| queries_per_lane(n, 8, cpu, Some(2))),
            [1, 1, 2, 2, 2, 2]
        );
        assert_eq!(
            [1, 16, 17, 32, 33, 197, 403].map(|n| queries_per_lane(n, 16, cpu, Some(4))),
            [1, 1, 2, 2, 4, 4, 4]
        );
        assert_eq!(
            [16, 32, 33, 64].map(|n| queries_per_lane(n, 32, cpu, None)),
            [1, 1, 2, 2]
        );
        assert_eq!(
            queries_per_lane(403, 32, wgpu::DeviceType::DiscreteGpu, None),
            1
        );
    }

    #[test]
    fn workgroups_shrink_to_the_subgroups_a_few_queries_need() {
        assert_eq!(
            [1, 8, 9, 16, 17, 33, 64, 300].map(|n| workgroup_size(n, 8, 1)),
            [8, 8, 16, 16, 32, 64, 64, 64]
        );
        assert_eq!([16, 64, 65].map(|n| workgroup_size(n, 8, 4)), [8, 16, 32]);
        assert_eq!([1, 32, 33].map(|n| workgroup_size(n, 32, 1)), [32, 32, 64]);
        assert_eq!(workgroup_size(1, 64, 1), 64);
    }

    #[test]
    fn generated_sources_carry_their_constants() {
        let sg = super::source_sg(16, 5, 4, 2, 32, super::Rows::Buffers).unwrap();
        for c in [
            "const SG: u32 = 16u;",
            "const D4: u32 = 5u;",
            "const KR: u32 = 1u;",
            "const QPL: u32 = 4u;",
            "const WG: u32 = 32u;",
            "const KT: u32 = 2u;",
        ] {
            assert!(sg.contains(c), "{c}");
        }
        let dec = super::source_dec(32, 16, 4, 5, false).unwrap();
        for c in [
            "const SG: u32 = 32u;",
            "const KT: u32 = 4u;",
            "const NB: u32 = 5u;",
        ] {
            assert!(dec.contains(c), "{c}");
        }
        assert!(
            !["//@", "/*@"]
                .iter()
                .any(|m| sg.contains(m) || dec.contains(m)),
            "every marker is filled"
        );
    }

    #[test]
    fn decoding_serves_sequences_together_only_where_they_share_keys_on_a_cpu() {
        let cpu = wgpu::DeviceType::Cpu;
        assert_eq!(
            [(5, 233), (8, 1), (1, 233), (9, 233), (5, 0)].map(|(b, s)| decode_together(b, s, cpu)),
            [true, true, false, false, false]
        );
        assert!(!decode_together(5, 233, wgpu::DeviceType::DiscreteGpu));
    }

    #[test]
    fn key_tiles_stay_within_the_keys() {
        let cpu = wgpu::DeviceType::Cpu;
        assert_eq!(
            [1, 2, 3, 4, 5, 240].map(|n| keys_per_tile(n, cpu, false)),
            [1, 2, 2, 4, 4, 4]
        );
        assert_eq!(keys_per_tile(240, cpu, true), 1);
        assert_eq!(keys_per_tile(240, wgpu::DeviceType::DiscreteGpu, false), 1);
    }

    #[test]
    fn t5_buckets_match_torch_table() {
        // (relative position, bucket) from torch, moto-architecture.md §5.2.
        let table: &[(i64, usize)] = &[
            (0, 0),
            (1, 17),
            (7, 23),
            (8, 24),
            (11, 24),
            (12, 25),
            (15, 25),
            (16, 26),
            (22, 26),
            (23, 27),
            (31, 27),
            (32, 28),
            (45, 28),
            (46, 29),
            (63, 29),
            (64, 30),
            (-1, 1),
            (-7, 7),
            (-8, 8),
            (-11, 8),
            (-12, 9),
            (-15, 9),
            (-16, 10),
            (-22, 10),
            (-23, 11),
            (-31, 11),
            (-32, 12),
            (-45, 12),
            (-46, 13),
            (-63, 13),
            (-64, 14),
        ];
        for &(r, b) in table {
            assert_eq!(t5_bucket(r, 32, 128, true), b, "relative position {r}");
        }
    }
}
