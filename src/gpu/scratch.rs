//! Scratch textures that a matmul's X and residual, and the tensor an attention reads K and V
//! from, are copied into on CPU adapters (see ops/matmul/scratch.rs, ops/attention.rs, `pack_x.wgsl`).
//!
//! lavapipe loads a storage buffer one lane and one 4-byte word at a time, each load a
//! bounds-checked branch that goes through the stack, while it fetches a texel as one 16-byte
//! load per lane. The subgroup matmuls load an X row per lane every 4 k steps, so reading X
//! from a texture, copy included, runs them faster on lavapipe. Where X's rows are whole texels
//! 256 bytes apart (the models' matmuls) the queue copies it, which is cheaper again than
//! pack_x.wgsl.
//!
//! One texture per use ([`Scratch`]) and width (K/4 texels for X) is kept and reused by every
//! kernel of that width: the copy into it and the kernel that reads it are recorded back to
//! back, and a queue runs its dispatches in order with a barrier between a write and a read.
//! It grows to the most rows asked for. Rows a multiple of 4 KiB long get a cache line of
//! padding ([`padded_width`]).

use super::tensor::TextureWeights;
use super::Gpu;
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Rows a scratch texture is rounded up to, so that nearby row counts share one.
const ROWS: usize = 64;

/// The width (texels) to allocate for rows of `width` texels where their stride would be a
/// multiple of 4 KiB (K = 1024, 3072, 4096: lavapipe lays a texture's rows out linearly), with
/// one 64-byte cache line more. The subgroup matmuls load a row of X per lane at the same
/// column, so rows 4 KiB apart fall in one L1 set and evict each other; one line more gives
/// each row a set of its own. 768-wide rows (3 KiB) gain nothing from the same padding.
fn padded_width(width: usize) -> Option<usize> {
    (width > 0 && (16 * width).is_multiple_of(4096)).then_some(width + 4)
}

/// What a scratch texture holds: one kernel may read two at once (a matmul's X and its
/// residual), so each use has textures of its own.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Scratch {
    /// A matmul's X, or the tensor an attention reads K and V from.
    Input,
    /// A matmul's residual.
    Residual,
    /// The rows a norm reads.
    Norm,
}

/// Kept textures by use and width (texels): their height (rows) and the texture.
type ByWidth = HashMap<(Scratch, usize), (usize, Arc<TextureWeights>)>;

#[derive(Default)]
pub(crate) struct ScratchTextures {
    by_width: Mutex<ByWidth>,
}

impl ScratchTextures {
    /// Bytes held by the kept textures.
    pub(crate) fn bytes(&self) -> u64 {
        let map = self.by_width.lock().unwrap_or_else(|p| p.into_inner());
        map.iter().map(|((_, w), (h, _))| (w * h * 16) as u64).sum()
    }
}

impl Gpu {
    /// A `width` x (at least `rows`) Rgba32Uint texture that a copy ([`super::Graph::copy_to_texture`])
    /// or a kernel ([`super::BindKind::TextureWriteU32`]) writes and kernels then read
    /// ([`super::BindKind::TextureU32`]).
    /// In poison mode (tests) each call gets a fresh one filled with NaN, so a texel the
    /// writing kernel misses shows up in the result.
    pub fn scratch_texture(&self, width: usize, rows: usize) -> Result<Arc<TextureWeights>> {
        self.scratch_texture_for(Scratch::Input, width, rows)
    }

    /// [`Gpu::scratch_texture`] for `use_`: textures of different uses are never the same one.
    pub fn scratch_texture_for(
        &self,
        use_: Scratch,
        width: usize,
        rows: usize,
    ) -> Result<Arc<TextureWeights>> {
        let width = padded_width(width)
            .filter(|&w| self.texture_fits(w, 1))
            .unwrap_or(width);
        let height = rows.div_ceil(ROWS) * ROWS;
        let height = if self.texture_fits(width, height) {
            height
        } else {
            rows
        };
        if !self.texture_fits(width, height) {
            let limit = self.limits.max_texture_dimension_2d as u64;
            return Err(Error::TooLarge {
                name: format!("scratch texture ({width}x{rows} texels)"),
                bytes: width.max(rows) as u64,
                limit,
            });
        }
        if self.poison.load(std::sync::atomic::Ordering::Relaxed) {
            let nan = f32::NAN.to_bits().to_le_bytes();
            let bytes: Vec<u8> = nan
                .iter()
                .copied()
                .cycle()
                .take(width * height * 16)
                .collect();
            return Ok(Arc::new(self.upload_texture_u32x4(
                "scratch (poisoned)",
                &bytes,
                width,
                height,
            )?));
        }
        let mut map = self
            .scratch
            .by_width
            .lock()
            .unwrap_or_else(|p| p.into_inner());
        if let Some((h, t)) = map.get(&(use_, width)) {
            if *h >= height {
                return Ok(t.clone());
            }
        }
        let t = Arc::new(self.empty_texture_u32x4(
            "scratch",
            width,
            height,
            wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST,
        )?);
        map.insert((use_, width), (height, t.clone()));
        Ok(t)
    }
}

#[cfg(test)]
mod tests {
    use super::padded_width;

    #[test]
    fn rows_a_multiple_of_4_kib_long_get_one_cache_line_more() {
        assert_eq!(padded_width(256), Some(260)); // K = 1024 floats
        assert_eq!(padded_width(768), Some(772)); // 12 KiB: a fused QKV row of 16 heads of 64
        assert_eq!(padded_width(192), None); // K = 768: 3 KiB
        assert_eq!(padded_width(0), None);
    }
}
