//! Weights packed once at load: (Kp, Np) f32 or f16 words, in a buffer or, on CPU adapters,
//! a texture in a blocked layout.

use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Tensor};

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

/// Columns per block of a texture weight: the strip one 8-lane workgroup of matmul_tex.wgsl
/// (8 columns a lane), matmul_sg2 (f32) and matmul_sg_h8 (f16) reads; matmul_sg_h16 reads two
/// blocks, matmul_sg4 / matmul_sg8 two and four.
const TEX_BLOCK_COLUMNS: usize = 64;

/// Texture rows of padding after each block's Kp/4 (see [`TexLayout`]).
pub(super) const TEX_BLOCK_PAD_ROWS: usize = 1;

/// Texel columns per block: 16 (f32, 4 floats a texel) or 8 (f16, 8 halves a texel).
pub(super) fn tex_block(f16: bool) -> usize {
    TEX_BLOCK_COLUMNS / if f16 { 8 } else { 4 }
}

/// Where a texture weight's texels lie: blocks of `TEX_BLOCK_COLUMNS` columns, each stored as
/// Kp/4 texture rows of its 4 k rows side by side (1 KiB f32, 512 B f16), so that a workgroup
/// walks its column strip through memory in order. Row-major, a strip is 256 bytes every row
/// pitch (several KiB): lavapipe's textures are linear, and at 16 rows with the weights read
/// once (T5, decoding) the cache prefetchers did not follow that stride. Nor did they follow
/// half a block: f16 blocks of 16 texels, of which the 1-row kernel's workgroup reads 8, read
/// at half the bandwidth of 8-texel blocks. Each block has one texture row of padding after
/// its Kp/4: blocks K·64 (f16) or K·128 (f32) bytes apart sit a multiple of 4 KiB apart
/// whenever K % 32 == 0, where two blocks read at once share cache sets and evict each other. 2^`shift` blocks sit side by side per texture row where the rows
/// per block would pass the adapter's height limit.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TexLayout {
    /// Texel columns per block (`tex_block`).
    pub block: usize,
    pub shift: u32,
    /// Texture rows per block: Kp/4 and one of padding.
    pub block_rows: usize,
    pub width: usize,
    pub height: usize,
}

impl TexLayout {
    /// The layout of a K x N weight, if the adapter's texture limit allows one.
    pub fn new(gpu: &Gpu, k: usize, n: usize, f16: bool) -> Option<Self> {
        let blocks = texels_per_row(n, f16).div_ceil(tex_block(f16));
        (0..=blocks.next_power_of_two().trailing_zeros())
            .map(|shift| Self::with_shift(k, n, f16, shift))
            .find(|l| gpu.texture_fits(l.width, l.height))
    }

    fn with_shift(k: usize, n: usize, f16: bool, shift: u32) -> Self {
        let blocks = texels_per_row(n, f16).div_ceil(tex_block(f16));
        let block_rows = pad4(k) / 4 + TEX_BLOCK_PAD_ROWS;
        TexLayout {
            block: tex_block(f16),
            shift,
            block_rows,
            width: (4 * tex_block(f16)) << shift,
            height: blocks.div_ceil(1 << shift) * block_rows,
        }
    }

    /// `texels` (row-major (Kp, texels_per_row), 4 words each) in this layout, zero padded.
    fn arrange(&self, texels: &[[u32; 4]], row: usize) -> Vec<[u32; 4]> {
        let mut out = vec![[0u32; 4]; self.width * self.height];
        let per = 1usize << self.shift;
        for (r, line) in texels.chunks_exact(row).enumerate() {
            for (t, &v) in line.iter().enumerate() {
                let (blk, tb) = (t / self.block, self.block);
                let x = (blk % per) * 4 * tb + (r % 4) * tb + t % tb;
                let y = (blk / per) * self.block_rows + r / 4;
                out[y * self.width + x] = v;
            }
        }
        out
    }
}

/// Whether a weight of K x N is held as a texture: on CPU adapters with read-only storage
/// textures, where lavapipe fetches a texel as one 16-byte load per lane while a buffer load
/// runs a bounds-checked loop over the lanes for each 4-byte word. f16 weights need
/// Np % 16 == 0 (the 16-column kernel's width). Same outputs to the bit, faster at every row
/// count, most at 1–16 rows. They are bound as read-only storage textures rather than sampled
/// ones: lavapipe's sampled fetch computes each lane's mip level and loads its row pitch.
/// `mm_no_tex` keeps every weight in a buffer (`mm_no_h8` / `mm_no_h16` the
/// f16 ones).
pub fn weight_texture_wanted(gpu: &Gpu, k: usize, n: usize, f16: bool) -> bool {
    let ov = gpu.overrides;
    let shape_ok = if f16 {
        pad4(n).is_multiple_of(16) && !(ov.mm_no_h8 || ov.mm_no_h16)
    } else {
        true
    };
    gpu.kernel_device() == wgpu::DeviceType::Cpu
        && gpu.caps.storage_texture
        && !ov.mm_no_tex
        && shape_ok
        && TexLayout::new(gpu, k, n, f16).is_some()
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
    pub(super) fn offset(&self) -> usize {
        self.buffer().map_or(0, |t| t.offset)
    }
}

pub(super) fn pad4(n: usize) -> usize {
    n.div_ceil(4) * 4
}

/// Packs `w` (shape given by `layout`, K inputs, N outputs) into (Kp, Np) on the host.
pub fn pack_host(w: &[f32], k: usize, n: usize, layout: WeightLayout) -> Result<Vec<f32>> {
    if w.len() != k * n {
        return Err(Error::shape(format!(
            "weight has {} values, expected {k}x{n}",
            w.len()
        )));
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
    pub fn new(
        gpu: &Gpu,
        name: &str,
        w: &[f32],
        k: usize,
        n: usize,
        layout: WeightLayout,
        bias: Option<&[f32]>,
    ) -> Result<Self> {
        Self::new_as(gpu, name, w, k, n, layout, bias, false)
    }

    /// [`Self::new`], storing the weight as f16 when `f16` (as a texture where
    /// [`weight_texture_wanted`]).
    #[allow(clippy::too_many_arguments)]
    pub fn new_as(
        gpu: &Gpu,
        name: &str,
        w: &[f32],
        k: usize,
        n: usize,
        layout: WeightLayout,
        bias: Option<&[f32]>,
        f16: bool,
    ) -> Result<Self> {
        let texture = weight_texture_wanted(gpu, k, n, f16);
        Self::new_in(gpu, name, w, k, n, layout, bias, f16, texture)
    }

    /// [`Self::new_as`] with the choice of texture (for f16, Np % 16 == 0) or buffer made by
    /// the caller (tests run both).
    #[allow(clippy::too_many_arguments)]
    pub fn new_in(
        gpu: &Gpu,
        name: &str,
        w: &[f32],
        k: usize,
        n: usize,
        layout: WeightLayout,
        bias: Option<&[f32]>,
        f16: bool,
        texture: bool,
    ) -> Result<Self> {
        let tex = match texture {
            true => Some(
                TexLayout::new(gpu, k, n, f16).ok_or_else(|| Error::TooLarge {
                    name: format!("texture weight `{name}` ({k}x{n})"),
                    bytes: (k * n) as u64,
                    limit: gpu.limits.max_texture_dimension_2d as u64,
                })?,
            ),
            false => None,
        };
        Self::build(gpu, name, w, k, n, layout, bias, f16, tex)
    }

    /// A texture weight with 2^`shift` blocks per texture row, where [`TexLayout::new`] would
    /// choose fewer (tests of the wide layouts that only very large weights need).
    #[allow(clippy::too_many_arguments)]
    pub fn new_texture_shifted(
        gpu: &Gpu,
        name: &str,
        w: &[f32],
        k: usize,
        n: usize,
        layout: WeightLayout,
        bias: Option<&[f32]>,
        f16: bool,
        shift: u32,
    ) -> Result<Self> {
        // upload_texture_u32x4 refuses a layout past the adapter's texture limit.
        Self::build(
            gpu,
            name,
            w,
            k,
            n,
            layout,
            bias,
            f16,
            Some(TexLayout::with_shift(k, n, f16, shift)),
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn build(
        gpu: &Gpu,
        name: &str,
        w: &[f32],
        k: usize,
        n: usize,
        layout: WeightLayout,
        bias: Option<&[f32]>,
        f16: bool,
        tex: Option<TexLayout>,
    ) -> Result<Self> {
        if tex.is_some() && f16 && !pad4(n).is_multiple_of(16) {
            return Err(Error::shape(format!("`{name}`: an f16 texture weight needs N rounded up to 4 to be a multiple of 16 (N = {n})")));
        }
        let packed = pack_host(w, k, n, layout)?;
        let h: Vec<half::f16> = if f16 {
            packed.iter().map(|&v| half::f16::from_f32(v)).collect()
        } else {
            Vec::new()
        };
        let store = if let Some(l) = tex {
            let texels: &[[u32; 4]] = if f16 {
                bytemuck::cast_slice(&h)
            } else {
                bytemuck::cast_slice(&packed)
            };
            let arranged = l.arrange(texels, texels_per_row(n, f16));
            WeightStore::Texture(
                gpu.upload_texture_u32x4(name, bytemuck::cast_slice(&arranged), l.width, l.height)?,
                l,
            )
        } else if f16 {
            WeightStore::Buffer(gpu.upload_bytes(
                name,
                bytemuck::cast_slice(&h),
                &[pad4(k), pad4(n)],
                DType::F16,
            )?)
        } else {
            WeightStore::Buffer(gpu.upload_f32(name, &packed, &[pad4(k), pad4(n)])?)
        };
        let bias = match bias {
            Some(bv) => {
                if bv.len() != n {
                    return Err(Error::shape(format!(
                        "bias of `{name}` has {} values, expected {n}",
                        bv.len()
                    )));
                }
                let mut p = bv.to_vec();
                p.resize(pad4(n), 0.0);
                Some(gpu.upload_f32(&format!("{name}.bias"), &p, &[pad4(n)])?)
            }
            None => None,
        };
        Ok(PackedWeight {
            store,
            bias,
            k,
            n,
            f16,
        })
    }
}
