//! Matmul with fused epilogue: Y = act(X·W + b) + R. Weights are packed once at load into
//! (Kp, Np) row-major f32 (K, N rounded up to 4, zero padded), from either the PyTorch Linear
//! layout (N, K) or the HF Conv1D layout (K, N), so one kernel serves both.

use super::{generated, groups, params, u32_of, COMMON};
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Gpu, Graph, KernelDesc, Tensor};

const MATMUL_COMMON: &str = include_str!("../../shaders/matmul_common.wgsl");
const PORTABLE: &str = include_str!("../../shaders/matmul.wgsl");
const SUBGROUP: &str = include_str!("../../shaders/matmul_sg.wgsl");
const SUBGROUP_H8: &str = include_str!("../../shaders/matmul_sg_h8.wgsl");
const SUBGROUP_H16: &str = include_str!("../../shaders/matmul_sg_h16.wgsl");
const PORTABLE_TEX: &str = include_str!("../../shaders/matmul_tex.wgsl");
const TILED: &str = include_str!("../../shaders/matmul_tiled.wgsl");
const SPLITK: &str = include_str!("../../shaders/matmul_splitk.wgsl");
const COOP: &str = include_str!("../../shaders/matmul_coop.wgsl");
const TEXEL: &str = include_str!("../../shaders/matmul_texel.wgsl");
pub const PACK_X: KernelDesc = KernelDesc { name: "pack_x", source: include_str!("../../shaders/pack_x.wgsl"), entry: "main", bindings: &[BindKind::Read, BindKind::Read, BindKind::TextureWriteU32] };
const PARAMS_BINDING: &str = "@group(0) @binding(8) var<uniform> p: Params;";
const BINDINGS: &[BindKind] = &[BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::ReadWrite, BindKind::Read, BindKind::ReadWrite];
/// BINDINGS plus the weight's texture (binding 8; the params move to 9).
const BINDINGS_TEX: &[BindKind] = &[BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::ReadWrite, BindKind::Read, BindKind::ReadWrite, BindKind::TextureU32];
/// BINDINGS_TEX plus X's scratch texture (binding 9; the params move to 10).
const BINDINGS_XTEX: &[BindKind] = &[BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::ReadWrite, BindKind::Read, BindKind::ReadWrite, BindKind::TextureU32, BindKind::TextureU32];
/// BINDINGS_XTEX and the residual's scratch texture (binding 10).
const BINDINGS_XRTEX: &[BindKind] = &[BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::Read, BindKind::ReadWrite, BindKind::Read, BindKind::ReadWrite, BindKind::TextureU32, BindKind::TextureU32, BindKind::TextureU32];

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

/// Layout of a weight as stored in a checkpoint.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WeightLayout {
    /// PyTorch `nn.Linear`: (out N, in K), y = x·Wᵀ.
    OutIn,
    /// HF `Conv1D`: (in K, out N), y = x·W.
    InOut,
}

/// A weight packed for the matmul kernels: (Kp, Np) f32, or f16 pairs in u32 words (half the
/// memory; the kernels widen to f32 and accumulate in f32); bias (Np) f32.
#[derive(Debug)]
pub struct PackedWeight {
    pub store: WeightStore,
    pub bias: Option<Tensor>,
    pub k: usize,
    pub n: usize,
    pub f16: bool,
}

/// Where a packed weight lives.
#[derive(Debug)]
pub enum WeightStore {
    /// A storage buffer of (Kp, Np) values (possibly several matrices, batch stride `sb`).
    Buffer(Tensor),
    /// One matrix as an Rgba32Uint texture in [`TexLayout`], where [`weight_texture_wanted`].
    Texture(crate::gpu::TextureWeights, TexLayout),
}

/// Texels per k row of a texture weight of N columns: 8 halves (f16) or 4 floats' bits (f32)
/// per texel.
fn texels_per_row(n: usize, f16: bool) -> usize {
    pad4(n) / if f16 { 8 } else { 4 }
}

/// Texel columns per block of a texture weight: the widest strip one workgroup reads
/// (matmul_sg2 and matmul_sg_h16 on 8-lane subgroups).
const TEX_BLOCK: usize = 16;

/// Where a texture weight's texels lie: blocks of [`TEX_BLOCK`] texel columns, each stored as
/// Kp/4 texture rows of its 4 k rows side by side (64 texels, 1 KiB), so that a workgroup walks
/// its column strip through memory in order. Row-major, a strip is 256 bytes every row pitch
/// (several KiB): lavapipe's textures are linear, and at 16 rows with the weights read once
/// (T5, decoding) the cache prefetchers did not follow that stride. 2^`shift` blocks sit side by
/// side per texture row where Kp/4 rows per block would pass the adapter's height limit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TexLayout {
    pub shift: u32,
    pub width: usize,
    pub height: usize,
}

impl TexLayout {
    /// The layout of a K x N weight, if the adapter's texture limit allows one.
    pub fn new(gpu: &Gpu, k: usize, n: usize, f16: bool) -> Option<Self> {
        let blocks = texels_per_row(n, f16).div_ceil(TEX_BLOCK);
        (0..=blocks.next_power_of_two().trailing_zeros()).map(|shift| Self::with_shift(k, n, f16, shift)).find(|l| gpu.texture_fits(l.width, l.height))
    }

    fn with_shift(k: usize, n: usize, f16: bool, shift: u32) -> Self {
        let blocks = texels_per_row(n, f16).div_ceil(TEX_BLOCK);
        TexLayout { shift, width: (4 * TEX_BLOCK) << shift, height: blocks.div_ceil(1 << shift) * (pad4(k) / 4) }
    }

    /// `texels` (row-major (Kp, texels_per_row), 4 words each) in this layout, zero padded.
    fn arrange(&self, texels: &[[u32; 4]], row: usize) -> Vec<[u32; 4]> {
        let mut out = vec![[0u32; 4]; self.width * self.height];
        let kq = texels.len() / row / 4;
        let per = 1usize << self.shift;
        for (r, line) in texels.chunks_exact(row).enumerate() {
            for (t, &v) in line.iter().enumerate() {
                let blk = t / TEX_BLOCK;
                let x = (blk % per) * 4 * TEX_BLOCK + (r % 4) * TEX_BLOCK + t % TEX_BLOCK;
                let y = (blk / per) * kq + r / 4;
                out[y * self.width + x] = v;
            }
        }
        out
    }
}

/// Whether a weight of K x N is held as a texture: on CPU adapters with read-only storage
/// textures, where lavapipe fetches a texel as one 16-byte load per lane while a buffer load
/// runs a bounds-checked loop over the lanes for each 4-byte word. f16 weights need
/// Np % 16 == 0 (the 16-column kernel's width). Same outputs to the bit; in interleaved runs
/// (row-major sampled textures against buffers) f16 weights ran 1.03–1.12x faster at 197–237
/// rows and 2048³, 1.1–1.7x at 1–8 rows; f32 weights 1.02–1.19x at 16–2048 rows and 1.1–1.8x at
/// 1–8 rows. The blocked [`TexLayout`] then ran 1.3–2.2x faster at 16 rows with the weights read
/// once (T5 shapes, 6–12 weights in turn) and 1.0–1.2x at 197–237 rows (f16). Bound as read-only
/// storage textures rather than sampled ones (lavapipe's sampled fetch computes each lane's mip
/// level and loads its row pitch, ~150 instructions per fetch), the kernels ran 1.2–2.4x faster
/// at 1–16 rows and 1.0–1.2x at 197 rows.
/// `MOTO_MM_NO_TEX=1` keeps every weight in a buffer (`MOTO_MM_NO_H8` / `MOTO_MM_NO_H16` the
/// f16 ones).
pub fn weight_texture_wanted(gpu: &Gpu, k: usize, n: usize, f16: bool) -> bool {
    let ov = gpu.overrides;
    let shape_ok = if f16 { pad4(n).is_multiple_of(16) && !(ov.mm_no_h8 || ov.mm_no_h16) } else { true };
    gpu.kernel_device() == wgpu::DeviceType::Cpu && gpu.caps.storage_texture && !ov.mm_no_tex && shape_ok && TexLayout::new(gpu, k, n, f16).is_some()
}

impl PackedWeight {
    /// The weight's buffer, if it is held in one.
    pub fn buffer(&self) -> Option<&Tensor> {
        match &self.store {
            WeightStore::Buffer(t) => Some(t),
            WeightStore::Texture(..) => None,
        }
    }

    /// Element offset of the weight in its buffer (0 for a texture).
    fn offset(&self) -> usize {
        self.buffer().map_or(0, |t| t.offset)
    }
}

/// A buffer-weight kernel's full text: the shared helpers, then `src`, turned into its f16-weight
/// variant with `f16`.
fn buffer_weight_source(src: String, f16: bool) -> String {
    format!("{COMMON}\n{}", if f16 { f16_variant(&src) } else { src })
}

/// Turns f32 kernel text into the f16-weight variant.
fn f16_variant(src: &str) -> String {
    src.replace("var<storage, read> b: array<vec4<f32>>; // B_DECL", "var<storage, read> b: array<vec2<u32>>; // B_DECL")
        .replace("return b[i]; // B_LOAD", "let w = b[i]; return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y)); // B_LOAD")
}

fn pad4(n: usize) -> usize {
    n.div_ceil(4) * 4
}

/// Packs `w` (shape given by `layout`, K inputs, N outputs) into (Kp, Np) on the host.
pub fn pack_host(w: &[f32], k: usize, n: usize, layout: WeightLayout) -> Result<Vec<f32>> {
    if w.len() != k * n {
        return Err(Error::shape(format!("weight has {} values, expected {k}x{n}", w.len())));
    }
    let (kp, np) = (pad4(k), pad4(n));
    let mut out = vec![0f32; kp * np];
    for kk in 0..k {
        for nn in 0..n {
            out[kk * np + nn] = match layout {
                WeightLayout::OutIn => w[nn * k + kk],
                WeightLayout::InOut => w[kk * n + nn],
            };
        }
    }
    Ok(out)
}

impl PackedWeight {
    /// Uploads a weight (K inputs, N outputs, in `layout`) and an optional bias (N).
    pub fn new(gpu: &Gpu, name: &str, w: &[f32], k: usize, n: usize, layout: WeightLayout, bias: Option<&[f32]>) -> Result<Self> {
        Self::new_as(gpu, name, w, k, n, layout, bias, false)
    }

    /// [`Self::new`], storing the weight as f16 when `f16` (as a texture where
    /// [`weight_texture_wanted`]).
    #[allow(clippy::too_many_arguments)]
    pub fn new_as(gpu: &Gpu, name: &str, w: &[f32], k: usize, n: usize, layout: WeightLayout, bias: Option<&[f32]>, f16: bool) -> Result<Self> {
        let texture = weight_texture_wanted(gpu, k, n, f16);
        Self::new_in(gpu, name, w, k, n, layout, bias, f16, texture)
    }

    /// [`Self::new_as`] with the choice of texture (for f16, Np % 16 == 0) or buffer made by
    /// the caller (tests run both).
    #[allow(clippy::too_many_arguments)]
    pub fn new_in(gpu: &Gpu, name: &str, w: &[f32], k: usize, n: usize, layout: WeightLayout, bias: Option<&[f32]>, f16: bool, texture: bool) -> Result<Self> {
        let tex = match texture {
            true => Some(TexLayout::new(gpu, k, n, f16).ok_or_else(|| Error::TooLarge { name: format!("texture weight `{name}` ({k}x{n})"), bytes: (k * n) as u64, limit: gpu.limits.max_texture_dimension_2d as u64 })?),
            false => None,
        };
        Self::build(gpu, name, w, k, n, layout, bias, f16, tex)
    }

    /// A texture weight with 2^`shift` blocks per texture row, where [`TexLayout::new`] would
    /// choose fewer (tests of the wide layouts that only very large weights need).
    #[allow(clippy::too_many_arguments)]
    pub fn new_texture_shifted(gpu: &Gpu, name: &str, w: &[f32], k: usize, n: usize, layout: WeightLayout, bias: Option<&[f32]>, f16: bool, shift: u32) -> Result<Self> {
        // upload_texture_u32x4 refuses a layout past the adapter's texture limit.
        Self::build(gpu, name, w, k, n, layout, bias, f16, Some(TexLayout::with_shift(k, n, f16, shift)))
    }

    #[allow(clippy::too_many_arguments)]
    fn build(gpu: &Gpu, name: &str, w: &[f32], k: usize, n: usize, layout: WeightLayout, bias: Option<&[f32]>, f16: bool, tex: Option<TexLayout>) -> Result<Self> {
        if tex.is_some() && f16 && !pad4(n).is_multiple_of(16) {
            return Err(Error::shape(format!("`{name}`: an f16 texture weight needs N rounded up to 4 to be a multiple of 16 (N = {n})")));
        }
        let packed = pack_host(w, k, n, layout)?;
        let h: Vec<half::f16> = if f16 { packed.iter().map(|&v| half::f16::from_f32(v)).collect() } else { Vec::new() };
        let store = if let Some(l) = tex {
            let texels: &[[u32; 4]] = if f16 { bytemuck::cast_slice(&h) } else { bytemuck::cast_slice(&packed) };
            let arranged = l.arrange(texels, texels_per_row(n, f16));
            WeightStore::Texture(gpu.upload_texture_u32x4(name, bytemuck::cast_slice(&arranged), l.width, l.height)?, l)
        } else if f16 {
            WeightStore::Buffer(gpu.upload_bytes(name, bytemuck::cast_slice(&h), &[pad4(k), pad4(n)], DType::F16)?)
        } else {
            WeightStore::Buffer(gpu.upload_f32(name, &packed, &[pad4(k), pad4(n)])?)
        };
        let bias = match bias {
            Some(bv) => {
                if bv.len() != n {
                    return Err(Error::shape(format!("bias of `{name}` has {} values, expected {n}", bv.len())));
                }
                let mut p = bv.to_vec();
                p.resize(pad4(n), 0.0);
                Some(gpu.upload_f32(&format!("{name}.bias"), &p, &[pad4(n)])?)
            }
            None => None,
        };
        Ok(PackedWeight { store, bias, k, n, f16 })
    }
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
    /// Subgroup kernel with eight column groups per lane (matmul_sg8), whatever the shape: f32
    /// texture weights only (CPU adapters, where tune.rs measured it faster).
    Subgroup8,
    /// Workgroup-memory tiles of 16·TR rows × 64 columns (matmul_tiled), TR = 1, 2 or 4 rows
    /// per invocation: what GPUs run (buffer weights only).
    Tiled(u32),
    /// TM = 1 to 16 rows per workgroup, K split over 32 slices of invocations
    /// (matmul_splitk): what GPUs run at 1–16 rows (buffer weights only).
    SplitK(u32),
    /// 64 × 64 tiles on 16×16×16 f16 cooperative matrices with f32 accumulation
    /// (matmul_coop): adapters with `Caps::coop` (MOTO_MM_COOP=1) at more than 16 rows.
    Coop,
    /// matmul_coop with its cooperative-matrix operations emulated ([`coop_emulated_source`]):
    /// checks the rest of that kernel on adapters without them (needs f16 and a fixed subgroup
    /// size); slow, for tests.
    CoopEmulated,
}

/// Source of the portable kernel with `tm` rows per invocation, its row loop unrolled.
pub fn portable_source(tm: u32, f16: bool) -> String {
    let fma: String = (0..tm)
        .map(|r| format!("{{ let a = load_x(xb, row0 + {r}u, k4); acc[{r}] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[{r}])))); }}\n        "))
        .collect();
    let store = unrolled_epilogue(tm, 1);
    let s = format!("{MATMUL_COMMON}\n{}", PORTABLE.replace("const TM: u32 = 8u;", &format!("const TM: u32 = {tm}u;")).replace("//@FMA", &fma).replace("//@STORE", &store));
    buffer_weight_source(s, f16)
}

/// Source of the tiled kernel with `tr` rows per invocation (tiles of 16·tr rows).
pub fn tiled_source(tr: u32, f16: bool) -> String {
    let s = format!("{MATMUL_COMMON}\n{}", TILED.replace("const TR: u32 = 4u;", &format!("const TR: u32 = {tr}u;")));
    buffer_weight_source(s, f16)
}

/// Source of the split-K kernel with `tm` rows per workgroup.
pub fn splitk_source(tm: u32, f16: bool) -> String {
    let body = SPLITK.replace("const TM: u32 = 8u;", &format!("const TM: u32 = {tm}u;")).replace("const RR: u32 = 4u;", &format!("const RR: u32 = {}u;", tm.min(4)));
    let s = format!("{MATMUL_COMMON}\n{body}");
    buffer_weight_source(s, f16)
}

/// Source of the cooperative-matrix kernel for subgroup size `sg`: the `enable` directives must
/// open the module, before the shared helpers.
pub fn coop_source(sg: u32, f16: bool) -> String {
    let body = COOP.replace("const SG: u32 = 32u;", &format!("const SG: u32 = {sg}u;"));
    format!("enable f16;\nenable wgpu_cooperative_matrix;\n{}", buffer_weight_source(format!("{MATMUL_COMMON}\n{body}"), f16))
}

/// [`coop_source`] with its cooperative-matrix operations done by plain loads and FMAs, for
/// adapters without them (the tests on lavapipe): every other line of the kernel (tile loads,
/// f16 staging, fragment offsets, the staged epilogue) runs as written. A fragment becomes the
/// 256 / `sg` elements a lane owns (element l + sg·j); a loaded A or B fragment becomes its
/// offset in workgroup memory, read when it is multiplied, which the stage's barriers make
/// the same values. The rewrite follows matmul_coop.wgsl's lines (a unit test checks that no
/// cooperative-matrix operation is left).
pub fn coop_emulated_source(sg: u32, f16: bool) -> String {
    let src = coop_source(sg, f16).replace("enable wgpu_cooperative_matrix;\n", "");
    let fe = 256 / sg;
    let emu = format!(
        "struct Frag {{ v: array<f32, {fe}> }}
// C (16 × 16) += A (16 × 16 at xs[a], row stride 32) · B (16 × 16 at bs[b], row stride 64).
fn emu_mma(a: u32, b: u32, acc: Frag, lane: u32) -> Frag {{
    var o = acc;
    for (var j = 0u; j < {fe}u; j++) {{
        let e = lane + SG * j;
        var sum = o.v[j];
        for (var k = 0u; k < 16u; k++) {{ sum += f32(xs[a + (e / 16u) * 32u + k]) * f32(bs[b + k * 64u + e % 16u]); }}
        o.v[j] = sum;
    }}
    return o;
}}
fn emu_store(c: Frag, at: u32, lane: u32) {{
    for (var j = 0u; j < {fe}u; j++) {{ let e = lane + SG * j; cs[at + (e / 16u) * 16u + e % 16u] = c.v[j]; }}
}}
"
    );
    let mut out = String::with_capacity(src.len() + emu.len());
    for line in src.lines() {
        let t = line.trim_start();
        let ind = &line[..line.len() - t.len()];
        let new = if let Some(v) = t.strip_prefix("var ").and_then(|r| r.strip_suffix(": coop_mat16x16<f32, C>;")) {
            format!("{ind}var {v}: Frag;")
        } else if let Some((lhs, rest)) = t.split_once(" = coopLoadT<coop_mat16x16<f16, ") {
            // `let a0 = coopLoadT<coop_mat16x16<f16, A>>(&xs[OFF], 32u);` → `let a0 = OFF;`
            let off = rest.split_once(">>(&").and_then(|(_, r)| r.split_once('[')).and_then(|(_, r)| r.rsplit_once("], ")).map_or(rest, |(o, _)| o);
            format!("{ind}{lhs} = {off};")
        } else if let Some((lhs, args)) = t.split_once(" = coopMultiplyAdd(") {
            format!("{ind}{lhs} = emu_mma({}, lane);", args.trim_end_matches(");"))
        } else if let Some(args) = t.strip_prefix("coopStoreT(") {
            let c = args.split(',').next().unwrap_or_default();
            format!("{ind}emu_store({c}, 256u * s, lane);")
        } else if t.starts_with("let st = &cs[") {
            continue;
        } else {
            line.to_string()
        };
        out.push_str(&new);
        out.push('\n');
        if t.starts_with("var<workgroup> cs:") {
            out.push_str(&emu);
        }
    }
    out
}

/// Rows per invocation of the tiled kernel for M rows: the smallest tile (16·TR rows) that
/// holds M, up to 64 rows.
pub fn tiled_rows(m: usize) -> u32 {
    match m {
        0..=16 => 1,
        17..=32 => 2,
        _ => 4,
    }
}

/// Whether the adapter runs the tiled kernel: 256 invocations and 16 KiB of workgroup memory
/// per workgroup (WebGPU's defaults; some downlevel adapters offer a little less).
pub fn tiled_fits(l: &wgpu::Limits) -> bool {
    l.max_compute_invocations_per_workgroup >= 256 && l.max_compute_workgroup_size_x >= 256 && l.max_compute_workgroup_storage_size >= 16 * 1024
}

/// Largest row tile by device type: CPU adapters (lavapipe) keep accumulators in cached stack
/// memory and gain from tiles up to 64 rows; on GPUs a lane's accumulators are registers, so
/// tiles stay at 32 rows (32 vec4 = 128 registers per lane).
pub fn max_tile_rows(device: wgpu::DeviceType) -> u32 {
    match device {
        wgpu::DeviceType::Cpu => 64,
        _ => 32,
    }
}

/// Rows loaded per lane (row tile TM = sg·rpl) of the subgroup kernel for M rows: a larger
/// tile amortises the B loads over more rows (cost per row ≈ 1 + 8/TM, fitted on lavapipe:
/// TM 64 runs about 1.13x faster per row than TM 32), padding M up to a multiple of TM wastes
/// rows. M = 197 → TM 40 (200 rows) instead of 32 (224) or 64 (256); M = 16 (T5 tokens) → TM 16
/// (at 9–16 rows 1.2–1.8x faster than a 32-row tile). Where the f32 and f16 texture-weight
/// kernels load X from the scratch texture, `max_rows` is far lower ([`X_TEXTURE_ROWS_PER_LANE`]).
pub fn rows_per_lane(m: usize, sg: u32, max_rows: u32) -> u32 {
    let hi = (max_rows / sg).max(1);
    (1..=hi)
        .min_by(|&a, &b| {
            let cost = |r: u32| {
                let tm = (sg * r) as f64;
                (m as f64 / tm).ceil() * tm * (1.0 + 8.0 / tm)
            };
            cost(a).total_cmp(&cost(b)).then(b.cmp(&a))
        })
        .unwrap_or(1)
}

/// Source of the subgroup kernel (one column group per lane) for subgroup size `sg` and `rpl`
/// rows loaded per lane (row tile TM = sg·rpl).
pub fn subgroup_source(sg: u32, rpl: u32, wg: u32, f16: bool) -> String {
    let src = subgroup_groups_source(sg, rpl, wg, 1);
    buffer_weight_source(src, f16)
}

/// Column groups per lane (1, 2 or 4, at most `max`) of the f32 subgroup kernels for N/4 =
/// `np4` vec4 columns, a workgroup covering `unit` vec4 columns per group. Each doubling halves
/// the X broadcasts per FMA, but a workgroup then covers twice the columns, so N pads further
/// (with 64-wide workgroups two groups would pad N = 768 by a third). Relative cost per padded
/// column on lavapipe: two groups 0.82 of one (about 1.2x); four 0.74 with texture weights
/// (one process, same outputs to the bit: 1.06–1.15x over two at eight shapes from 16×768×3072
/// to 197×4096×1024, 1.30x at 2048³, 0.96–1.08x at 237×768×2304). Ties keep fewer groups.
/// Eight groups (f32 texture weights, matmul_sg8) are a candidate at `cost8`, their cost per
/// padded column as measured on the adapter in use (tune.rs).
pub fn column_groups(np4: usize, unit: usize, max: u32, cost8: Option<f64>) -> u32 {
    let cost = |g: u32, f: f64| (np4.div_ceil(g as usize * unit) * g as usize * unit) as f64 * f;
    [(1, 1.0), (2, SG2_COST), (4, SG4_COST)]
        .into_iter()
        .chain(cost8.map(|c| (8, c)))
        .filter(|&(g, _)| g <= max)
        .min_by(|a, b| cost(a.0, a.1).total_cmp(&cost(b.0, b.1)))
        .map_or(1, |(g, _)| g)
}

/// Cost per padded column of two column groups per lane, relative to one (see
/// [`column_groups`]); with X from the scratch texture too (per padded row and column, see
/// [`X_TEXTURE_ROWS_PER_LANE`]).
pub const SG2_COST: f64 = 0.82;

/// Cost per padded column of four column groups per lane, relative to one (see
/// [`column_groups`]), where X is loaded from its buffer; tune.rs measures eight against it.
pub const SG4_COST: f64 = 0.74;

/// [`SG4_COST`] of the texture-weight kernels where X comes from the scratch texture, at
/// [`X_TEXTURE_ROWS_PER_LANE`] (see there).
pub const SG4_COST_X_TEXTURE: f64 = 0.90;

/// Largest rows per lane of the f32 texture-weight subgroup kernels at one, two, four and
/// eight column groups (and of matmul_sg_h16, four groups of f16 columns) where X comes from
/// the scratch texture (gpu/scratch.rs). With X loads that cheap, a lane's accumulators
/// decide, not how often a B texel is reused. On lavapipe (AMD EPYC host; one process, each
/// tile in turn, best of four rounds) at six shapes from 197×1024×1024 to 2048³, two groups at
/// 2 rows per lane ran 45.3–54.7 GFLOP/s and the tiles these replace (four groups at 5 rows,
/// 40-row tiles) 38.0–40.5; one group at 4 rows 35.6–49.1, two at 3 rows 39.9–46.2, four at 1
/// row 27.4–48.3, four at 2 rows 29.7–44.2, eight at 1 row 33.9–36.6. Per padded row and
/// column, in another such run, two groups at 2 rows cost 0.79–0.90 of one group at 4 and four
/// at 1 row 0.87–1.04. f16 weights at 16 columns per lane: 1 row 53.5–55.0, 5 rows 39.8–44.5.
/// Loading X from its buffer, the older tiles stay ahead (four groups at 5 rows 25.3 GFLOP/s
/// at 197×1024×4096 against 20.5 for two groups at 2): there [`H16_MAX_ROWS`] and
/// [`SG8_MAX_ROWS`] hold. See BENCHMARKS.md, twenty-first set.
pub const X_TEXTURE_ROWS_PER_LANE: [u32; 4] = [4, 2, 1, 1];

/// Cost per padded column of four column groups of the f32 texture-weight kernels, by where X
/// is loaded from.
pub fn sg4_cost(x_texture: bool) -> f64 {
    if x_texture {
        SG4_COST_X_TEXTURE
    } else {
        SG4_COST
    }
}

/// Largest row tile (rows) of the f32 texture-weight subgroup kernel at `groups` (1, 2, 4 or
/// 8) column groups per lane, subgroup size `sg`, X from the scratch texture or its buffer,
/// within `cap` rows.
pub fn texture_rows_cap(groups: u32, sg: u32, x_texture: bool, cap: u32) -> u32 {
    let rows = if x_texture {
        sg * X_TEXTURE_ROWS_PER_LANE[groups.trailing_zeros().min(3) as usize]
    } else {
        match groups {
            8 => SG8_MAX_ROWS,
            4 => H16_MAX_ROWS,
            _ => cap,
        }
    };
    rows.min(cap)
}

/// Column groups per lane of an automatic f32 texture-weight subgroup matmul of `m` rows and
/// N/4 = `np4` vec4 columns, workgroups of `wg` invocations, at most `max_groups` groups, eight
/// a candidate at their measured cost `cost8` (tune.rs): the count of least cost per padded
/// row·column × padded rows × padded columns, each at its row tile ([`texture_rows_cap`]);
/// ties keep fewer groups.
pub fn texture_column_groups(m: usize, np4: usize, sg: u32, wg: u32, max_groups: u32, cost8: Option<f64>, x_texture: bool, cap: u32) -> u32 {
    let rpl = |g: u32| rows_per_lane(m, sg, texture_rows_cap(g, sg, x_texture, cap));
    let cost = |g: u32, f: f64| {
        let tm = (sg * rpl(g)) as usize;
        let cols = g as usize * wg as usize;
        (m.div_ceil(tm) * tm) as f64 * (np4.div_ceil(cols) * cols) as f64 * f
    };
    [(1, 1.0), (2, SG2_COST), (4, sg4_cost(x_texture))]
        .into_iter()
        .chain(cost8.map(|c| (8, c)))
        .filter(|&(g, _)| g <= max_groups)
        .min_by(|a, b| cost(a.0, a.1).total_cmp(&cost(b.0, b.1)))
        .map_or(1, |(g, _)| g)
}

/// Source of the subgroup kernel with four column groups per lane (matmul_sg.wgsl; dispatched
/// as "matmul_sg4") reading f32 weights from a texture.
pub fn subgroup4_texture_source(sg: u32, rpl: u32, wg: u32) -> String {
    f32_texture_variant(&format!("{COMMON}\n{}", subgroup_groups_source(sg, rpl, wg, 4)))
}

/// Source of the subgroup kernel with eight column groups per lane (matmul_sg.wgsl; dispatched
/// as "matmul_sg8") reading f32 weights from a texture: half the X broadcasts per FMA of four
/// groups, at a smaller row tile ([`SG8_MAX_ROWS`]).
pub fn subgroup8_texture_source(sg: u32, rpl: u32, wg: u32) -> String {
    f32_texture_variant(&format!("{COMMON}\n{}", subgroup_groups_source(sg, rpl, wg, 8)))
}

/// Largest row tile of matmul_sg8: 8 column groups of 24 rows are 192 vec4 accumulators per
/// lane. On lavapipe on an AMD EPYC host (one process, each setting in turn), 24-row tiles ran
/// 29.0–33.5 GFLOP/s at five shapes from 197×1024×1024 to 403×768×768, 32-row tiles 29.8–33.0,
/// 16-row tiles 20.4–32.0, and matmul_sg4 at 40 rows 22.9–27.9.
pub const SG8_MAX_ROWS: u32 = 24;

/// Workgroup size of the subgroup matmuls: one subgroup on CPU adapters, where a workgroup runs
/// on one thread with its subgroups one after another, so a smaller workgroup only cuts the
/// columns finer (more workgroups to share out between threads, less padding of N); 64
/// invocations on GPUs.
fn subgroup_workgroup(gpu: &Gpu, sg: u32) -> u32 {
    if gpu.kernel_device() == wgpu::DeviceType::Cpu && !gpu.overrides.mm_wg64 {
        sg
    } else {
        64.max(sg)
    }
}

/// Accumulator, B value and output column names of column group g in the subgroup kernels.
const ACC: [&str; 8] = ["acc", "acc2", "acc3", "acc4", "acc5", "acc6", "acc7", "acc8"];
const BVAL: [&str; 8] = ["b", "e", "f", "h", "g4", "g5", "g6", "g7"];
const COL: [&str; 8] = ["col4", "col4b", "col4c", "col4d", "col4e", "col4f", "col4g", "col4h"];

/// Unrolled load, FMA and store bodies of the subgroup kernels with `groups` column groups per
/// lane (matmul_sg 1, matmul_sg2 and matmul_sg_h8 2, matmul_sg_h16 4): lane j's X rows reach
/// every lane by subgroupBroadcast and feed each group's 4-FMA chain.
fn group_bodies(sg: u32, rpl: u32, groups: usize) -> (String, String, String) {
    let load: String = (0..rpl).map(|i| format!("let a{i} = load_x(xb, my_row + {i}u, k4);\n        ")).collect();
    let mut fma = String::new();
    for j in 0..sg {
        for i in 0..rpl {
            let r = j * rpl + i;
            fma.push_str(&format!("{{ let a = subgroupBroadcast(a{i}, {j}u);"));
            for g in 0..groups {
                let (acc, b) = (ACC[g], BVAL[g]);
                fma.push_str(&format!(" {acc}[{r}] = fma(vec4<f32>(a.x), {b}0, fma(vec4<f32>(a.y), {b}1, fma(vec4<f32>(a.z), {b}2, fma(vec4<f32>(a.w), {b}3, {acc}[{r}]))));"));
            }
            fma.push_str(" }\n        ");
        }
    }
    (load, fma, unrolled_epilogue(sg * rpl, groups))
}

/// The epilogue of a kernel whose `rows` × `groups` accumulators (ACC, at vec4 columns COL of
/// rows row0 + r) are unrolled: the bias added and Y stored per accumulator, then the
/// activation and the residual applied to Y in a loop over the rows (matmul_common.wgsl:
/// `finish`), so that their code is inlined once per column group, not per accumulator.
/// lavapipe inlines every call before it drops the dead ones: with store() per accumulator, a
/// 40-row matmul_sg4 took 5–7 s to build and about 20 s more to compile; see BENCHMARKS.md.
fn unrolled_epilogue(rows: u32, groups: usize) -> String {
    let each = |f: &dyn Fn(u32, usize) -> String| -> String { (0..rows).map(|r| (0..groups).map(|g| f(r, g)).collect::<String>() + "\n    ").collect() };
    let biases: String = (0..groups).map(|g| format!("let bias{g} = bias_at({});\n        ", COL[g])).collect();
    let finish: String = (0..groups).map(|g| format!("finish(batch, row0 + r, {}); ", COL[g])).collect();
    let acts: String = (0..rows).flat_map(|r| (0..groups).map(move |g| format!("{a}[{r}] = act4({a}[{r}]); ", a = ACC[g]))).collect();
    let res: String = (0..rows).flat_map(|r| (0..groups).map(move |g| format!("{}[{r}] += res_at(batch, row0 + {r}u, {}); ", ACC[g], COL[g]))).collect();
    format!(
        "if (p.has_bias != 0u) {{\n        {biases}{}}}\n    \
         {DIRECT}if (ACT != 0u || p.relu != 0u) {{ {acts}}}\n    {DIRECT}if (p.has_res != 0u) {{ {res}}}\n    \
         {}if ({FINISH}) {{\n        for (var r = 0u; r < {rows}u; r++) {{ {finish}}}\n    }}",
        each(&|r, g| format!("{}[{r}] += bias{g}; ", ACC[g])),
        each(&|r, g| format!("put(batch, row0 + {r}u, {}, {}[{r}]); ", COL[g], ACC[g])),
    )
}

/// Markers of [`unrolled_epilogue`] that [`direct_epilogue_variant`] switches: two
/// commented-out lines applying the activation and adding the residual to every accumulator
/// before it is stored, and the condition of the loop that otherwise reads Y back to do so.
const DIRECT: &str = "//@DIRECT ";
const FINISH: &str = "ACT != 0u || p.relu != 0u || p.has_res != 0u /*@FINISH*/";

/// Column indices (col4.., clamped c..), accumulators and B loads of matmul_sg.wgsl with `groups`
/// column groups per lane (the other kernels declare theirs).
fn column_group_bodies(groups: usize) -> (String, String, String) {
    const CLAMPED: [&str; 8] = ["c", "cb", "cc", "cd", "ce", "cf", "cg", "ch"];
    let mut cols = match groups {
        1 => "let col4 = unit * SG + lane;\n    ".to_string(),
        2 => "let col4 = unit * 2u * SG + lane;\n    let col4b = col4 + SG;\n    ".to_string(),
        // A lane's 4 or 8 consecutive vec4 columns.
        g => format!("let q = unit * SG + lane;\n    let col4 = {g}u * q;\n    ") + &(1..g).map(|i| format!("let {} = col4 + {i}u;\n    ", COL[i])).collect::<String>(),
    };
    let (mut acc, mut bload) = (String::new(), String::new());
    for g in 0..groups {
        let (c, b) = (CLAMPED[g], BVAL[g]);
        cols.push_str(&format!("let {c} = min({}, p.np4 - 1u);\n    ", COL[g]));
        acc.push_str(&format!("var {}: array<vec4<f32>, TM>;\n    ", ACC[g]));
        for j in 0..4 {
            bload.push_str(&format!("let {b}{j} = load_bk(bo + {j}u * p.np4 + {c}, {c}, k4, {j}u);\n        "));
        }
    }
    (cols, acc, bload)
}

/// Source of the f32-weight subgroup kernel (matmul_sg.wgsl) with `groups` column groups per
/// lane, for subgroup size `sg`, `rpl` rows loaded per lane and workgroups of `wg` invocations.
fn subgroup_groups_source(sg: u32, rpl: u32, wg: u32, groups: usize) -> String {
    let (cols, acc, bload) = column_group_bodies(groups);
    let kernel = SUBGROUP.replace("//@COLS", &cols).replace("//@ACC", &acc).replace("//@BLOAD", &bload);
    fill_generated(&format!("{MATMUL_COMMON}\n{kernel}"), sg, rpl, groups).replace("@workgroup_size(64)", &format!("@workgroup_size({wg})"))
}

fn fill_generated(src: &str, sg: u32, rpl: u32, groups: usize) -> String {
    let (load, fma, store) = group_bodies(sg, rpl, groups);
    src.replace("const SG: u32 = 8u;", &format!("const SG: u32 = {sg}u;"))
        .replace("const RPL: u32 = 4u;", &format!("const RPL: u32 = {rpl}u;"))
        .replace("//@LOAD", &load)
        .replace("//@FMA", &fma)
        .replace("//@STORE", &store)
}

/// Source of the subgroup kernel with two column groups per lane (matmul_sg.wgsl; dispatched as
/// "matmul_sg2").
pub fn subgroup2_source(sg: u32, rpl: u32, wg: u32, f16: bool) -> String {
    let src = subgroup_groups_source(sg, rpl, wg, 2);
    buffer_weight_source(src, f16)
}

/// Source of a kernel that reads f16 weights as vec4<u32> words (8 halves per 16-byte load):
/// matmul_common.wgsl with B declared that way (with `tex`, the texture `bt` instead) and the
/// `lo` / `hi` unpack helpers, then `kernel` with `groups` column groups per lane, for
/// workgroups of `wg` invocations.
fn packed_f16_source(kernel: &str, sg: u32, rpl: u32, wg: u32, groups: usize, tex: bool) -> String {
    let src = fill_generated(&format!("{}\n{kernel}", f16_words_common(tex)), sg, rpl, groups).replace("@workgroup_size(64)", &format!("@workgroup_size({wg})"));
    format!("{COMMON}\n{src}")
}

/// matmul_common.wgsl for kernels that read f16 weights as words of 8 halves: B declared as
/// array<vec4<u32>> (or, with `tex`, the texture `bt` at binding 8 and the params at 9), and
/// the lo / hi unpack helpers.
fn f16_words_common(tex: bool) -> String {
    const UNPACK: &str = "// Words of 8 halves: columns 0-3 (lo) and 4-7 (hi), widened to f32.\n\
fn lo(w: vec4<u32>) -> vec4<f32> { return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y)); }\n\
fn hi(w: vec4<u32>) -> vec4<f32> { return vec4<f32>(unpack2x16float(w.z), unpack2x16float(w.w)); }\n";
    let mut common = MATMUL_COMMON
        .replace("var<storage, read> b: array<vec4<f32>>; // B_DECL", "var<storage, read> b: array<vec4<u32>>; // B_DECL")
        .replace("return b[i]; // B_LOAD", "return vec4<f32>(f32(i)); // B_LOAD: unused, the kernel loads B itself");
    if tex {
        common = common.replace(PARAMS_BINDING, TEXEL);
    }
    format!("{common}\n{UNPACK}")
}

/// `src` (a portable or subgroup f32-weight kernel) reading its weight from the texture `bt`
/// (binding 8, params at 9) instead of the buffer.
fn f32_texture_variant(src: &str) -> String {
    src.replace(PARAMS_BINDING, TEXEL)
        .replace("return load_b(i); // BK_LOAD", "return bitcast<vec4<f32>>(wtexel(c, k4, j)); // BK_LOAD")
}

/// `src` (a subgroup kernel reading its weight from a texture) loading X rows from the scratch
/// texture `xt` (binding 9, params at 10) that [`pack_x`] fills (a queue copy or pack_x.wgsl),
/// instead of the buffer.
pub fn x_texture_variant(src: &str) -> String {
    const TEX_PARAMS: &str = "@group(0) @binding(9) var<uniform> p: Params;";
    const XT: &str = "@group(0) @binding(9) var xt: texture_storage_2d<rgba32uint, read>;\n@group(0) @binding(10) var<uniform> p: Params;";
    const LOAD_X: &str = "fn load_x(base: u32, row_in: u32, k4: u32) -> vec4<f32> {\n    let row = min(row_in, p.m - 1u); // rows past M compute values that are never stored\n    return bitcast<vec4<f32>>(textureLoad(xt, vec2<u32>(k4, row)));\n}";
    replace_fn(src, "load_x", LOAD_X).replace(TEX_PARAMS, XT)
}

/// `src` with the WGSL function `name` (its definition up to the first line that is a lone
/// `}`) replaced by `def`.
fn replace_fn(src: &str, name: &str, def: &str) -> String {
    let start = src.find(&format!("fn {name}(")).unwrap_or_else(|| panic!("the source defines {name}"));
    let end = start + src[start..].find("\n}").unwrap_or_else(|| panic!("{name} ends")) + 2;
    format!("{}{def}{}", &src[..start], &src[end..])
}

/// `src` (an [`x_texture_variant`]) with the epilogue applied to the accumulators before they
/// are stored, the residual read from the scratch texture `rt` (binding 10, params at 11) that
/// [`pack_residual`] fills (without a residual another texture is bound there, unread). The
/// unrolled epilogue otherwise stores Y, then reads it back and the residual in a loop over the
/// rows (`finish`): two buffer loads per output, which lavapipe runs a lane and a word at a
/// time. Inlined per accumulator instead, the residual loads read from a buffer made lavapipe
/// compile for many seconds (40-row tiles, see unrolled_epilogue); from a texture a load is
/// one texel fetch, and the row tiles where X is a texture hold 32 accumulators per lane.
/// Cold weights, one process, alternating (BENCHMARKS.md, twenty-second set): with a residual
/// 197×1024×1024 45.8 → 55.7 GFLOP/s, 403×768×768 47.9 → 58.8, 403×3072×768 36.4 → 56.7,
/// about the speed without one.
pub fn direct_epilogue_variant(src: &str) -> String {
    const XT_PARAMS: &str = "@group(0) @binding(10) var<uniform> p: Params;";
    const RT: &str = "@group(0) @binding(10) var rt: texture_storage_2d<rgba32uint, read>;\n@group(0) @binding(11) var<uniform> p: Params;";
    const RES_AT: &str = "fn res_at(batch: u32, row: u32, col4: u32) -> vec4<f32> {\n    return bitcast<vec4<f32>>(textureLoad(rt, vec2<u32>(min(col4, p.np4 - 1u), min(row, p.m - 1u))));\n}";
    replace_fn(src, "res_at", RES_AT).replace(XT_PARAMS, RT).replace(DIRECT, "").replace(FINISH, "false")
}

/// Copies a matmul's residual (M rows of N values) into a scratch texture of its own, texel
/// (c, row) = R[row, 4c .. 4c + 3], zero past N, for a kernel that reads X from a texture (`xt`
/// there) and applies its epilogue directly ([`direct_epilogue_variant`]). A queue copy where
/// the rows are whole texels 256 bytes apart, else pack_x.wgsl. None without a residual, for
/// batched problems, past the texture limits or with `MOTO_MM_NO_RTEX`.
fn pack_residual(g: &mut Graph, a: &MatmulArgs, xt: bool) -> Result<Option<std::sync::Arc<crate::gpu::TextureWeights>>> {
    let Some(r) = a.epi.residual else { return Ok(None) };
    let np4 = pad4(a.w.n) / 4;
    if !xt || g.gpu.overrides.mm_no_rtex || a.batch > 1 || !g.gpu.texture_fits(np4, a.m) {
        return Ok(None);
    }
    let t = g.gpu.scratch_texture_for(crate::gpu::Scratch::Residual, np4, a.m)?;
    fill_scratch(g, r, a.m, a.w.n, a.ldr, &t)?;
    Ok(Some(t))
}

/// Copies `rows` rows of `cols` values of `src` (row stride `ld`, from the tensor's offset) into
/// the scratch texture `t`, texel (c, row) = values 4c .. 4c + 3, zero past `cols`: by the queue
/// where the rows are whole texels 256 bytes apart (a memcpy on lavapipe; the compute pass is
/// split there), else by pack_x.wgsl (`MOTO_MM_PACK_X=1`: always).
pub(crate) fn fill_scratch(g: &mut Graph, src: &Tensor, rows: usize, cols: usize, ld: usize, t: &crate::gpu::TextureWeights) -> Result<()> {
    let width = pad4(cols) / 4;
    let row_bytes = 4 * ld;
    // A row stride below the row (0: one row for every row) is pack_x.wgsl's too.
    if cols.is_multiple_of(4) && ld >= cols && row_bytes.is_multiple_of(256) && src.offset.is_multiple_of(4) && !g.gpu.overrides.mm_pack_x {
        return g.copy_to_texture(src, u32_of(row_bytes, "row stride")?, t, width as u32, u32_of(rows, "rows")?);
    }
    let words = [u32_of(rows, "rows")?, u32_of(cols, "columns")?, width as u32, u32_of(ld, "row stride")?, u32_of(src.offset, "offset")?];
    let xvec = (cols.is_multiple_of(4) && ld.is_multiple_of(4) && src.offset.is_multiple_of(4)) as u32 as f64;
    g.dispatch(&PACK_X, &[("XVEC", xvec)], &[], &[Binding::T(src), Binding::T(src), Binding::Tex(&t.view)], &params(&words), [groups(width, 64), rows as u32, 1])
}

/// The texture bound as `rt` where the epilogue is applied directly
/// ([`direct_epilogue_variant`]): X from the texture `xt` and the residual, if any, from `rt`
/// (else `xt`, which the kernel then does not read). None (the epilogue loop) with a residual
/// that is not in a texture, or with `MOTO_MM_NO_RTEX`.
fn direct_epilogue_texture<'a>(g: &Graph, a: &MatmulArgs, xt: Option<&'a crate::gpu::TextureWeights>, rt: Option<&'a crate::gpu::TextureWeights>) -> Option<&'a crate::gpu::TextureWeights> {
    let xt = xt.filter(|_| !g.gpu.overrides.mm_no_rtex)?;
    match (a.epi.residual, rt) {
        (None, _) => Some(xt),
        (Some(_), rt) => rt,
    }
}

/// Copies X into a scratch texture for a subgroup kernel that reads its weight from a
/// texture, where one holds it (one problem, M rows and K/4 texels within the texture limit,
/// not turned off with `MOTO_MM_NO_XTEX`): see gpu/scratch.rs for why. Rows of whole texels
/// 256-byte aligned are copied by the queue (a memcpy on lavapipe; the compute pass is split
/// there), other X by pack_x.wgsl, which pads K with zeros (`MOTO_MM_PACK_X=1`: always). With
/// the copy, single matmuls ran 1.07–1.14x faster than with pack_x.wgsl at 240×1024×1024,
/// 197×4096×1024 and f16 197×1024×1024 (AMD EPYC host). In the released policy step the two
/// were a wash on the GPU side (best 3505 against 3523 ms) and the copies, which split the
/// compute pass, cost about 0.7 ms of host time (BENCHMARKS.md, eighteenth set).
fn pack_x(g: &mut Graph, a: &MatmulArgs) -> Result<Option<std::sync::Arc<crate::gpu::TextureWeights>>> {
    let kp4 = pad4(a.w.k) / 4;
    if g.gpu.overrides.mm_no_xtex || a.batch > 1 || !g.gpu.texture_fits(kp4, a.m) {
        return Ok(None);
    }
    let t = g.gpu.scratch_texture(kp4, a.m)?;
    fill_scratch(g, a.x, a.m, a.w.k, a.ldx, &t)?;
    Ok(Some(t))
}

/// Source of the small-M kernel for texture weights (matmul_tex.wgsl), f16 or f32, with `tm`
/// rows per invocation for workgroups of `wg` invocations; `sg` (the subgroup size, 0 without
/// subgroups) sets the chunk of k4 steps whose X values the lanes load once and broadcast.
pub fn portable_tex_source(tm: u32, wg: u32, sg: u32, f16: bool) -> String {
    let chain = |acc: &str, b: &str, r: u32| format!("{acc}[{r}] = fma(vec4<f32>(a.x), w.{b}0, fma(vec4<f32>(a.y), w.{b}1, fma(vec4<f32>(a.z), w.{b}2, fma(vec4<f32>(a.w), w.{b}3, {acc}[{r}]))));");
    let rows = |a: &dyn Fn(u32) -> String| -> String { (0..tm).map(|r| format!("{{ let a = {}; {} {} }}\n        ", a(r), chain("acc", "b", r), chain("acc2", "e", r))).collect() };
    let fma = rows(&|r| format!("load_x(xb, row0 + {r}u, k4)"));
    let chunk = if sg == 0 {
        String::new()
    } else {
        let loads: String = (0..tm).map(|r| format!("let x{r} = load_x(xb, row0 + {r}u, kx);\n        ")).collect();
        let steps: String = (0..sg).map(|s| format!("{{\n        let w = bload(t, k4 + {s}u);\n        {}}}\n        ", rows(&|r| format!("subgroupBroadcast(x{r}, {s}u)")))).collect();
        format!("for (; k4 + SG <= kp4; k4 += SG) {{\n        let kx = k4 + lane;\n        {loads}{steps}}}")
    };
    let bload = if f16 {
        "let w0 = wtexel(t, k4, 0u); let w1 = wtexel(t, k4, 1u); let w2 = wtexel(t, k4, 2u); let w3 = wtexel(t, k4, 3u);\n    return Bk(lo(w0), lo(w1), lo(w2), lo(w3), hi(w0), hi(w1), hi(w2), hi(w3));"
    } else {
        "let c = 2u * t;\n    return Bk(bitcast<vec4<f32>>(wtexel(c, k4, 0u)), bitcast<vec4<f32>>(wtexel(c, k4, 1u)), bitcast<vec4<f32>>(wtexel(c, k4, 2u)), bitcast<vec4<f32>>(wtexel(c, k4, 3u)),\n        bitcast<vec4<f32>>(wtexel(c + 1u, k4, 0u)), bitcast<vec4<f32>>(wtexel(c + 1u, k4, 1u)), bitcast<vec4<f32>>(wtexel(c + 1u, k4, 2u)), bitcast<vec4<f32>>(wtexel(c + 1u, k4, 3u)));"
    };
    let store = unrolled_epilogue(tm, 2);
    let kernel = PORTABLE_TEX
        .replace("const TM: u32 = 8u;", &format!("const TM: u32 = {tm}u;"))
        .replace("const SG: u32 = 8u;", &format!("const SG: u32 = {sg}u;"))
        .replace("@workgroup_size(8)", &format!("@workgroup_size({wg})"))
        .replace("/*@LANE*/", if sg == 0 { "" } else { ", @builtin(subgroup_invocation_id) lane: u32" })
        .replace("//@BLOAD", bload)
        .replace("//@CHUNK", &chunk)
        .replace("//@FMA", &fma)
        .replace("//@STORE", &store);
    let common = if f16 { f16_words_common(true) } else { MATMUL_COMMON.replace(PARAMS_BINDING, TEXEL) };
    format!("{COMMON}\n{common}\n{kernel}")
}

/// Source of the f16-weight kernel with 8 columns per lane (matmul_sg_h8.wgsl) for workgroups
/// of `wg` invocations.
pub fn subgroup_h8_source(sg: u32, rpl: u32, wg: u32) -> String {
    packed_f16_source(SUBGROUP_H8, sg, rpl, wg, 2, false)
}

/// Largest row tile of the 16-columns-per-lane kernels (matmul_sg_h16, and matmul_sg4 for f32
/// weights): 4 column groups of 40 rows are 160 vec4 accumulators per lane. On lavapipe
/// (interleaved A/B, same outputs to the bit) matmul_sg_h16 at 40 rows ran 1.03–1.14x faster
/// than matmul_sg_h8 at 197, 237 and 2048 rows, while its own 48- and 64-row tiles ran
/// 0.86–0.98x and 32 rows 0.90–1.03x; matmul_sg4 at 32 and 48 rows ran 0.90–1.05x of 40, at 64
/// rows 0.68–1.03x.
pub const H16_MAX_ROWS: u32 = 40;

/// Source of the f16-weight kernel with 16 columns per lane (matmul_sg_h16.wgsl) for workgroups
/// of `wg` invocations; with `tex` it reads a texture weight (binding 8, params at 9).
pub fn subgroup_h16_source(sg: u32, rpl: u32, wg: u32, tex: bool) -> String {
    if !tex {
        return packed_f16_source(SUBGROUP_H16, sg, rpl, wg, 4, false);
    }
    let kernel = SUBGROUP_H16.replace("return b[bo + h + j * np8]; // W_LOAD", "return wtexel(2u * qc + h, k4, j); // TEX_LOAD");
    packed_f16_source(&kernel, sg, rpl, wg, 4, true)
}

/// Whether the f16 kernel with 8 columns per lane can read this weight: Np % 8 == 0 and the
/// weight and its batch stride start on 16-byte boundaries (both counted in vec4 columns).
fn h8_fits(w: &PackedWeight, np4: usize, sb4: usize) -> bool {
    w.f16 && np4.is_multiple_of(2) && (w.offset() / 4).is_multiple_of(2) && sb4.is_multiple_of(2)
}



/// Full description of one matmul dispatch over `batch` independent problems.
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
        Variant::Auto if g.gpu.kernel_device() != wgpu::DeviceType::Cpu && a.w.buffer().is_some() && tiled_fits(&g.gpu.limits) && !g.gpu.overrides.mm_no_tiled => {
            match a.m {
                1..=16 if !g.gpu.overrides.mm_no_splitk => Variant::SplitK(a.m as u32),
                // Tensor cores where asked for (an X row tile below 17 rows would be mostly padding).
                17.. if g.gpu.caps.coop => Variant::Coop,
                _ => Variant::Tiled(tiled_rows(a.m)),
            }
        }
        Variant::Auto => match sg {
            Some(_) if a.m > 8 => Variant::Subgroup,
            // One row tile of exactly M rows: every padded row costs its X loads and FMAs
            // (M = 5 beams: TM 5 ran 1.25–1.4x faster than TM 8 on lavapipe).
            _ => Variant::Portable(a.m.clamp(1, 8) as u32),
        },
        v => v,
    };
    // Checked once here for every kernel path below (buffer or texture weights).
    match variant {
        Variant::Portable(tm) if !(1..=8).contains(&tm) => return Err(Error::shape(format!("portable matmul row tile must be 1 to 8, got {tm}"))),
        Variant::Subgroup | Variant::Subgroup2 | Variant::Subgroup4 | Variant::Subgroup8 if sg.is_none() => return Err(Error::Gpu("subgroup matmul needs a fixed subgroup size".into())),
        Variant::Subgroup4 | Variant::Subgroup8 if a.w.f16 || a.w.buffer().is_some() => return Err(Error::shape("four or eight column groups per lane read f32 weights from a texture")),
        Variant::Tiled(tr) if ![1, 2, 4].contains(&tr) => return Err(Error::shape(format!("tiled matmul rows per invocation must be 1, 2 or 4, got {tr}"))),
        Variant::Tiled(_) if a.w.buffer().is_none() => return Err(Error::shape("the tiled matmul reads weights from a buffer, not a texture")),
        Variant::SplitK(tm) if !(1..=16).contains(&tm) => return Err(Error::shape(format!("split-K matmul rows per workgroup must be 1 to 16, got {tm}"))),
        Variant::SplitK(_) if a.w.buffer().is_none() => return Err(Error::shape("the split-K matmul reads weights from a buffer, not a texture")),
        Variant::Coop if !g.gpu.caps.coop => return Err(Error::Gpu("the cooperative-matrix matmul needs 16x16x16 f16 cooperative matrices, asked for with MOTO_MM_COOP=1 (see `moto info`)".into())),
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
    let xvec = k % 4 == 0 && a.ldx.is_multiple_of(4) && a.x.offset.is_multiple_of(4) && (a.batch <= 1 || a.sx.is_multiple_of(4));
    // X loads sit in the inner loop and the activation would run masked for every output
    // whichever is chosen: both are specializations (ReLU, cheap, is not).
    let act = match a.epi.act {
        None | Some(Act::Relu) => 0, // ReLU is the run-time flag above
        Some(act) => act as u32,
    };
    let aligned = |off: usize, ld: usize, stride: usize| off.is_multiple_of(4) && ld.is_multiple_of(4) && (a.batch <= 1 || stride.is_multiple_of(4));
    let yvec = n % 4 == 0 && aligned(a.y.offset, a.ldy, a.sy) && (a.epi.residual.is_none() || aligned(r_off, ldr, sr));
    let consts: [(&'static str, f64); 3] = [("XVEC", xvec as u32 as f64), ("ACT", act as f64), ("YVEC", yvec as u32 as f64)];
    let bias = a.w.bias.as_ref().map_or(Binding::None, Binding::T);
    let res = a.epi.residual.map_or(Binding::None, Binding::T);
    let b = a.w.buffer().map_or(Binding::None, Binding::T);
    let binds = [Binding::T(a.x), Binding::T(a.x), b, bias, res, Binding::T(a.y), res, Binding::T(a.y)];
    if let WeightStore::Texture(tex, _) = &a.w.store {
        return record_texture(g, a, variant, &tex.view, &binds, &consts, &words);
    }
    match variant {
        Variant::Subgroup | Variant::Subgroup2 => {
            let Some(sg) = sg else { unreachable!("checked above") };
            let rpl = rows_per_lane(a.m, sg, max_tile_rows(g.gpu.kernel_device()));
            let tm = (sg * rpl) as usize;
            // Two column groups double the accumulators per lane: lavapipe keeps them in cached
            // stack memory, a GPU in registers (2·32 rows of vec4 would spill).
            let wide_ok = g.gpu.kernel_device() == wgpu::DeviceType::Cpu;
            let ov = g.gpu.overrides;
            let wg = subgroup_workgroup(&g.gpu, sg);
            let two = variant == Variant::Subgroup2 || (wide_ok && !ov.mm_no_sg2 && column_groups(np4, wg as usize, 2, None) == 2);
            if wide_ok && h8_fits(a.w, np4, a.sb / 4) && !ov.mm_no_h8 {
                if np4.is_multiple_of(4) && !ov.mm_no_h16 {
                    // 16 columns per lane: a workgroup of one subgroup covers 4·sg vec4 columns;
                    // the row tile is capped for the accumulators (H16_MAX_ROWS).
                    let rpl = rows_per_lane(a.m, sg, H16_MAX_ROWS.min(max_tile_rows(g.gpu.kernel_device())));
                    let grid = [groups(np4, 4 * sg as usize), groups(a.m, (sg * rpl) as usize), a.batch as u32];
                    let kd = KernelDesc { name: "matmul_sg_h16", source: generated("h16", &[sg as u64, rpl as u64], || subgroup_h16_source(sg, rpl, sg, false)), entry: "main", bindings: BINDINGS };
                    return g.dispatch(&kd, &consts, &[], &binds, &params(&words), grid);
                }
                // One workgroup covers 2·wg vec4 columns; at 64 invocations 128 where two groups
                // pay off, else 64 (N = 768 would pad by a third).
                let wg = if wg == sg { sg } else { (if two { 64 } else { 32 }).max(sg) };
                let kd = KernelDesc { name: "matmul_sg_h8", source: generated("h8", &[sg as u64, rpl as u64, wg as u64], || subgroup_h8_source(sg, rpl, wg)), entry: "main", bindings: BINDINGS };
                return g.dispatch(&kd, &consts, &[], &binds, &params(&words), [groups(np4, 2 * wg as usize), groups(a.m, tm), a.batch as u32]);
            }
            if two {
                let kd = KernelDesc { name: "matmul_sg2", source: generated("sg2", &[sg as u64, rpl as u64, wg as u64, a.w.f16 as u64], || subgroup2_source(sg, rpl, wg, a.w.f16)), entry: "main", bindings: BINDINGS };
                return g.dispatch(&kd, &consts, &[], &binds, &params(&words), [groups(np4, 2 * wg as usize), groups(a.m, tm), a.batch as u32]);
            }
            let kd = KernelDesc { name: "matmul_sg", source: generated("sg", &[sg as u64, rpl as u64, wg as u64, a.w.f16 as u64], || subgroup_source(sg, rpl, wg, a.w.f16)), entry: "main", bindings: BINDINGS };
            g.dispatch(&kd, &consts, &[], &binds, &params(&words), [groups(np4, wg as usize), groups(a.m, tm), a.batch as u32])
        }
        Variant::Tiled(tr) => {
            let kd = KernelDesc { name: "matmul_tiled", source: generated("tiled", &[tr as u64, a.w.f16 as u64], || tiled_source(tr, a.w.f16)), entry: "main", bindings: BINDINGS };
            g.dispatch(&kd, &consts, &[], &binds, &params(&words), [groups(np4, 16), groups(a.m, 16 * tr as usize), a.batch as u32])
        }
        Variant::SplitK(tm) => {
            let kd = KernelDesc { name: "matmul_splitk", source: generated("splitk", &[tm as u64, a.w.f16 as u64], || splitk_source(tm, a.w.f16)), entry: "main", bindings: BINDINGS };
            g.dispatch(&kd, &consts, &[], &binds, &params(&words), [groups(np4, 8), groups(a.m, tm as usize), a.batch as u32])
        }
        Variant::Coop | Variant::CoopEmulated => {
            let Some(sg) = sg else { unreachable!("checked above: both need a fixed subgroup size") };
            let f16 = a.w.f16;
            let (name, source) = if variant == Variant::Coop {
                ("matmul_coop", generated("coop", &[sg as u64, f16 as u64], || coop_source(sg, f16)))
            } else {
                ("matmul_coop_emulated", generated("coop-emu", &[sg as u64, f16 as u64], || coop_emulated_source(sg, f16)))
            };
            let kd = KernelDesc { name, source, entry: "main", bindings: BINDINGS };
            g.dispatch(&kd, &consts, &[], &binds, &params(&words), [groups(np4, 16), groups(a.m, 64), a.batch as u32])
        }
        Variant::Portable(tm) => {
            let kd = KernelDesc { name: "matmul", source: generated("portable", &[tm as u64, a.w.f16 as u64], || portable_source(tm, a.w.f16)), entry: "main", bindings: BINDINGS };
            g.dispatch(&kd, &consts, &[], &binds, &params(&words), [groups(np4, 64), groups(a.m, tm as usize), a.batch as u32])
        }
        Variant::Auto | Variant::Subgroup4 | Variant::Subgroup8 => unreachable!("resolved and checked above"),
    }
}

/// Records a matmul whose weight is a texture (one matrix): f16 weights run the 16-column
/// subgroup kernel, f32 weights the f32 subgroup kernels with texture loads, and both run
/// matmul_tex.wgsl for the portable variant (1–8 row tiles).
fn record_texture(g: &mut Graph, a: &MatmulArgs, variant: Variant, tex: &wgpu::TextureView, binds: &[Binding], consts: &[(&'static str, f64)], words: &[u32]) -> Result<()> {
    if a.sb != 0 {
        return Err(Error::shape("a texture weight holds one matrix: its batch stride must be 0"));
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
            // 16 f16 columns per lane are four column groups: their row tiles (texture_rows_cap).
            let xt = pack_x(g, a)?;
            let rt = pack_residual(g, a, xt.is_some())?;
            let rt = direct_epilogue_texture(g, a, xt.as_deref(), rt.as_deref());
            let rpl = rows_per_lane(a.m, sg, texture_rows_cap(4, sg, xt.is_some(), max_tile_rows(g.gpu.kernel_device())));
            let grid = [groups(np4, 4 * sg as usize), groups(a.m, (sg * rpl) as usize), a.batch as u32];
            let (kd, tb) = with_x_texture(KernelDesc { name: "matmul_sg_h16", source: "", entry: "main", bindings: BINDINGS_TEX }, tb, xt.as_deref(), rt, ("h16t", &[sg as u64, rpl as u64]), || subgroup_h16_source(sg, rpl, sg, true));
            g.dispatch(&kd, consts, &[], &tb, &params(words), grid)
        }
        _ => unreachable!("variant resolved and checked by record"),
    }
}

/// `kd` with its generated source (cached under `key`, made by `make`), bound to `tb`; with a
/// scratch texture `xt`, the source that loads X from it ([`x_texture_variant`]) and `xt`
/// bound after the weight; with `rt` too, the epilogue applied directly, the residual read
/// from `rt` ([`direct_epilogue_variant`]), bound after `xt`.
fn with_x_texture<'a>(
    mut kd: KernelDesc,
    mut tb: Vec<Binding<'a>>,
    xt: Option<&'a crate::gpu::TextureWeights>,
    rt: Option<&'a crate::gpu::TextureWeights>,
    key: (&'static str, &[u64]),
    make: impl FnOnce() -> String,
) -> (KernelDesc, Vec<Binding<'a>>) {
    // A fixed-size key: this runs for every recorded matmul.
    let n = key.1.len();
    let mut args = [0u64; 5];
    args[..n].copy_from_slice(key.1);
    let rt = rt.filter(|_| xt.is_some());
    args[n] = xt.is_some() as u64 + rt.is_some() as u64;
    kd.source = generated(key.0, &args[..=n], || match (xt, rt) {
        (Some(_), Some(_)) => direct_epilogue_variant(&x_texture_variant(&make())),
        (Some(_), None) => x_texture_variant(&make()),
        _ => make(),
    });
    if let Some(t) = xt {
        kd.bindings = BINDINGS_XTEX;
        tb.push(Binding::Tex(&t.view));
    }
    if let Some(t) = rt {
        kd.bindings = BINDINGS_XRTEX;
        tb.push(Binding::Tex(&t.view));
    }
    (kd, tb)
}

/// The small-M kernel (matmul_tex.wgsl) for a texture weight, f16 or f32, `tm` rows per
/// invocation, in workgroups of 8 invocations (64 columns): lavapipe runs a workgroup on one
/// thread, and N = 768 then splits into 12 of them.
fn record_tex_small(g: &mut Graph, a: &MatmulArgs, tm: u32, tb: &[Binding], consts: &[(&'static str, f64)], words: &[u32]) -> Result<()> {
    const WG: u32 = 8;
    // X is shared within a subgroup, so a workgroup must be whole subgroups.
    let sg = g.gpu.caps.subgroup.filter(|&s| WG.is_multiple_of(s)).unwrap_or(0);
    let f16 = a.w.f16;
    let kd = KernelDesc { name: "matmul_tex", source: generated("tex", &[tm as u64, WG as u64, sg as u64, f16 as u64], || portable_tex_source(tm, WG, sg, f16)), entry: "main", bindings: BINDINGS_TEX };
    g.dispatch(&kd, consts, &[], tb, &params(words), [groups(pad4(a.w.n) / 4, 2 * WG as usize), groups(a.m, tm as usize), a.batch as u32])
}

/// [`record_texture`] for f32 weights at subgroup row tiles: the subgroup kernels (two column
/// groups where they pay off), loading B with texel fetches.
fn record_texture_f32(g: &mut Graph, a: &MatmulArgs, variant: Variant, tb: &[Binding], consts: &[(&'static str, f64)], words: &[u32]) -> Result<()> {
    let np4 = pad4(a.w.n) / 4;
    match (variant, g.gpu.caps.subgroup) {
        (Variant::Subgroup | Variant::Subgroup2 | Variant::Subgroup4 | Variant::Subgroup8, Some(sg)) => {
            let wg = subgroup_workgroup(&g.gpu, sg);
            let ov = g.gpu.overrides;
            let xt = pack_x(g, a)?;
            let rt = pack_residual(g, a, xt.is_some())?;
            let rt = direct_epilogue_texture(g, a, xt.as_deref(), rt.as_deref());
            let xtex = xt.is_some();
            let cap = max_tile_rows(g.gpu.kernel_device());
            let column_groups = match variant {
                Variant::Subgroup8 => 8,
                Variant::Subgroup4 => 4,
                Variant::Subgroup2 => 2,
                _ if ov.mm_no_sg2 => 1,
                _ => {
                    // Eight groups where the one-time measurement on this adapter found them
                    // cheaper, measured with X loaded as here.
                    let cost8 = (!ov.mm_no_sg8 && xtex != ov.mm_no_xtex).then(|| super::tune::sg8_cost(&g.gpu)).flatten();
                    texture_column_groups(a.m, np4, sg, wg, if ov.mm_no_sg4 { 2 } else { 8 }, cost8, xtex, cap)
                }
            };
            // By column groups: kernel, source key and source; the row tile by where X comes
            // from (texture_rows_cap).
            type Make = fn(u32, u32, u32) -> String;
            let (name, key, make): (&'static str, &'static str, Make) = match column_groups {
                8 => ("matmul_sg8", "sg8t", subgroup8_texture_source),
                4 => ("matmul_sg4", "sg4t", subgroup4_texture_source),
                2 => ("matmul_sg2", "sg2t", |sg, rpl, wg| f32_texture_variant(&subgroup2_source(sg, rpl, wg, false))),
                _ => ("matmul_sg", "sgt", |sg, rpl, wg| f32_texture_variant(&subgroup_source(sg, rpl, wg, false))),
            };
            let rpl = rows_per_lane(a.m, sg, texture_rows_cap(column_groups, sg, xtex, cap));
            let kd = KernelDesc { name, source: "", entry: "main", bindings: BINDINGS_TEX };
            let (kd, tb) = with_x_texture(kd, tb.to_vec(), xt.as_deref(), rt, (key, &[sg as u64, rpl as u64, wg as u64]), || make(sg, rpl, wg));
            let grid = [groups(np4, column_groups as usize * wg as usize), groups(a.m, (sg * rpl) as usize), a.batch as u32];
            g.dispatch(&kd, consts, &[], &tb, &params(words), grid)
        }
        _ => unreachable!("variant resolved and checked by record"),
    }
}


/// Y (.., N) = act(X (.., K)·W + b) + R, X contiguous; returns a new pooled tensor.
pub fn matmul(g: &mut Graph, x: &Tensor, w: &PackedWeight, epi: Epilogue) -> Result<Tensor> {
    matmul_variant(g, x, w, epi, Variant::Auto)
}

pub fn matmul_variant(g: &mut Graph, x: &Tensor, w: &PackedWeight, epi: Epilogue, variant: Variant) -> Result<Tensor> {
    if x.dtype != DType::F32 || x.cols() != w.k {
        return Err(Error::shape(format!("matmul: X {:?} does not match weight K = {}", x.shape, w.k)));
    }
    let m = x.rows();
    let mut shape = x.shape.clone();
    *shape.last_mut().unwrap_or(&mut 0) = w.n;
    if shape.is_empty() {
        shape = vec![w.n];
    }
    if let Some(r) = epi.residual {
        if r.shape != shape {
            return Err(Error::shape(format!("matmul: residual {:?} does not match output {shape:?}", r.shape)));
        }
    }
    let y = g.gpu.alloc(&shape, DType::F32)?;
    record(g, &MatmulArgs { x, w, y: &y, m, batch: 1, ldx: w.k, ldy: w.n, sx: 0, sb: 0, sy: 0, ldr: w.n, sr: 0, epi, variant })?;
    Ok(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_tiles_follow_the_padding_cost_model() {
        let cpu = max_tile_rows(wgpu::DeviceType::Cpu);
        assert_eq!(rows_per_lane(197, 8, cpu), 5); // 40-row tiles: 200 rows instead of 224 / 256
        assert_eq!(rows_per_lane(2048, 8, cpu), 8);
        assert_eq!(rows_per_lane(56, 8, cpu), 7);
        assert_eq!(rows_per_lane(16, 8, cpu), 2);
        assert_eq!(rows_per_lane(9, 8, cpu), 2);
        assert_eq!(rows_per_lane(197, 32, max_tile_rows(wgpu::DeviceType::DiscreteGpu)), 1);
        assert_eq!(rows_per_lane(197, 64, cpu), 1);
    }

    #[test]
    fn coop_emulation_leaves_no_cooperative_matrix_operation() {
        for sg in [8, 32] {
            let src = coop_emulated_source(sg, sg == 8);
            assert!(src.contains("fn emu_mma") && src.matches("emu_mma(").count() == 5 && src.matches("emu_store(").count() == 5, "sg {sg}");
            for op in ["coopLoad", "coopStore", "coopMultiplyAdd", "coop_mat", "wgpu_cooperative_matrix;", "&cs["] {
                assert!(!src.lines().filter(|l| !l.trim_start().starts_with("//")).any(|l| l.contains(op)), "sg {sg}: {op} left");
            }
        }
    }

    #[test]
    fn unrolled_kernels_inline_the_activation_and_residual_once_per_column_group() {
        // lavapipe inlines every call before it drops dead code, so what the unrolled kernels
        // call per accumulator sets their build time (BENCHMARKS.md, nineteenth set): a bias add
        // and a store each, the rest in finish() per column group (the direct lines commented
        // out; direct_epilogue_variant, for kernels with X and the residual in textures, turns
        // them on and drops the finishing loop).
        for (src, groups, accs) in [(subgroup4_texture_source(8, 5, 8), 4, 160), (subgroup_h16_source(8, 5, 8, true), 4, 160), (subgroup_source(8, 4, 64, false), 1, 32), (portable_tex_source(8, 8, 8, true), 2, 16), (portable_source(5, false), 1, 5)] {
            let body: String = src[src.find("fn main(").expect("a kernel")..].lines().filter(|l| !l.trim_start().starts_with("//@DIRECT")).collect::<Vec<_>>().join("\n");
            assert_eq!(body.matches("finish(").count(), groups);
            assert_eq!(body.matches("put(").count(), accs);
            assert_eq!(body.matches("+= bias").count(), accs);
            assert!(!body.contains("store(") && !body.contains("act4(") && !body.contains("act_res(") && !body.contains("res_at("));
        }
        // The direct epilogue: the activation and the residual per accumulator, no loop.
        let src = direct_epilogue_variant(&x_texture_variant(&f32_texture_variant(&subgroup2_source(8, 2, 8, false))));
        let body = &src[src.find("fn main(").expect("a kernel")..];
        let accs = 2 * 16;
        assert_eq!([body.matches("act4(").count(), body.matches("res_at(").count(), body.matches("put(").count()], [accs; 3]);
        assert!(!body.contains("finish(") || body.contains("if (false)"), "no loop reads Y back");
        assert!(src.contains("var rt: texture_storage_2d") && !src.contains("res4["), "the residual is read from its texture");
    }

    #[test]
    fn column_groups_weigh_padding() {
        // One-subgroup workgroups (8 vec4 columns): N = 768 takes 4, N = 30 one, N = 150 two.
        assert_eq!(column_groups(192, 8, 4, None), 4);
        assert_eq!(column_groups(8, 8, 4, None), 1);
        assert_eq!(column_groups(38, 8, 4, None), 2);
        // 64-wide workgroups: N = 768 would pad by a third at two groups; N = 1024 does not.
        assert_eq!(column_groups(192, 64, 2, None), 1);
        assert_eq!(column_groups(256, 64, 2, None), 2);
        assert_eq!(column_groups(192, 8, 2, None), 2);
        assert_eq!(column_groups(192, 8, 1, None), 1);
        // Eight groups: only where measured cheaper, and where N pads no worse than it gains
        // (N = 768 pads to none at 64 vec4 columns per workgroup; N = 800 to 896 columns at
        // four groups, 1024 at eight).
        assert_eq!(column_groups(192, 8, 8, Some(0.6)), 8);
        assert_eq!(column_groups(192, 8, 8, Some(0.8)), 4);
        assert_eq!(column_groups(192, 8, 4, Some(0.6)), 4);
        assert_eq!(column_groups(200, 8, 8, Some(0.7)), 4);
        assert_eq!(column_groups(200, 8, 8, Some(0.6)), 8);
    }

    #[test]
    fn texture_tiles_follow_where_x_is_loaded_from() {
        let tiles = |m, np4, x_texture, cost8| {
            let g = texture_column_groups(m, np4, 8, 8, 8, cost8, x_texture, 64);
            (g, rows_per_lane(m, 8, texture_rows_cap(g, 8, x_texture, 64)))
        };
        // X from the scratch texture: two groups at 2 rows per lane (16-row tiles) at the
        // models' shapes (MAE 197×·×1024, T5 16×·×768, the GPT 237×·×3072).
        assert_eq!(tiles(197, 256, true, None), (2, 2));
        assert_eq!(tiles(16, 192, true, None), (2, 2));
        assert_eq!(tiles(237, 768, true, None), (2, 2));
        // N = 120 (30 vec4 columns) pads to 32 at one group of 8, at two to 32 as well.
        assert_eq!(tiles(197, 30, true, None), (2, 2));
        // N = 36 (9 vec4): one group pads to 16 columns, two to 16, four to 32.
        assert_eq!(tiles(64, 9, true, None), (2, 2));
        // Eight groups (1 row per lane) only where measured cheaper than two per padded cell.
        assert_eq!(tiles(197, 256, true, Some(0.80)).0, 8);
        assert_eq!(tiles(197, 256, true, Some(0.90)).0, 2);
        // X from its buffer: the earlier tiles, four groups at 5 rows per lane (40-row tiles).
        assert_eq!(tiles(197, 256, false, None), (4, 5));
        assert_eq!(tiles(240, 256, false, Some(0.6)), (8, 3));
        // Row padding counts: at 197 rows eight groups' 24-row tiles pad to 216, four's 40-row
        // ones to 200 (0.70 · 216 > 0.74 · 200); at 240 neither pads.
        assert_eq!(tiles(197, 256, false, Some(0.70)).0, 4);
        assert_eq!(tiles(240, 256, false, Some(0.70)).0, 8);
        assert_eq!([1, 2, 4, 8].map(|g| texture_rows_cap(g, 8, true, 64)), [32, 16, 8, 8]);
        assert_eq!([1, 2, 4, 8].map(|g| texture_rows_cap(g, 8, false, 64)), [64, 64, 40, 24]);
    }

    #[test]
    fn tiled_kernel_tiles_and_limits() {
        assert_eq!([1, 16, 17, 32, 33, 237].map(tiled_rows), [1, 1, 2, 2, 4, 4]);
        let src = tiled_source(2, true);
        assert!(src.contains("const TR: u32 = 2u;") && src.contains("array<vec2<u32>>"));
        assert!(tiled_fits(&wgpu::Limits::default()));
        assert!(!tiled_fits(&wgpu::Limits::downlevel_defaults()));
        let src = splitk_source(5, true);
        assert!(src.contains("const TM: u32 = 5u;") && src.contains("const RR: u32 = 4u;") && src.contains("array<vec2<u32>>"));
        assert!(splitk_source(2, false).contains("const RR: u32 = 2u;"));
    }
}
