//! Tensors: a GPU buffer + shape + dtype. Activations come from a pool that hands buffers back
//! when the last handle drops; weights get buffers of their own; per-call inputs get buffers
//! kept for later inputs (inputs.rs).

use super::bind::{BindCache, Resource};
use super::inputs::InputPool;
use super::Gpu;
use crate::error::{Error, Result};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use wgpu::util::DeviceExt;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    F32,
    /// f16 values packed two per u32 word (weights only).
    F16,
    U32,
}

impl DType {
    pub fn bytes(self, n: usize) -> u64 {
        match self {
            DType::F32 | DType::U32 => 4 * n as u64,
            DType::F16 => 2 * n as u64,
        }
    }
}

const USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

/// Buffers are at least 16 bytes and a multiple of 16, so vec4 views of any tensor are valid.
fn padded(bytes: u64) -> u64 {
    bytes.max(16).div_ceil(16) * 16
}

/// Size classes: powers of two up to 1 MiB, then 1 MiB steps, so buffers are reused across
/// slightly different sequence lengths without wasting much.
pub(crate) fn bucket(bytes: u64) -> u64 {
    let b = padded(bytes);
    if b <= 1 << 20 {
        b.next_power_of_two()
    } else {
        b.div_ceil(1 << 20) << 20
    }
}

#[derive(Default)]
pub(crate) struct BufferPool {
    /// Free buffers by size, handed out lowest first: a forward that runs again gets the same
    /// buffers in the same places whatever order the last one returned them in, so its cached
    /// bind groups are found again (see bind.rs).
    free: Mutex<HashMap<u64, std::collections::BTreeSet<wgpu::Buffer>>>,
    total: Mutex<u64>,
}

impl BufferPool {
    fn take(&self, device: &wgpu::Device, bytes: u64) -> wgpu::Buffer {
        let size = bucket(bytes);
        if let Some(b) = self
            .free
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_mut(&size)
            .and_then(|f| f.pop_first())
        {
            return b;
        }
        *self.total.lock().unwrap_or_else(|p| p.into_inner()) += size;
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("activation"),
            size,
            usage: USAGE,
            mapped_at_creation: false,
        })
    }
    fn give(&self, buf: wgpu::Buffer) {
        self.free
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry(buf.size())
            .or_default()
            .insert(buf);
    }
    pub(crate) fn total_bytes(&self) -> u64 {
        *self.total.lock().unwrap_or_else(|p| p.into_inner())
    }
}

/// Owns one buffer; pooled ones go back to the pool on drop. Recorded graphs keep their own
/// clones of the raw buffer, so a buffer handed out again later in the same graph is only
/// written after every earlier dispatch that reads it (dispatches run in recording order).
pub(crate) struct Storage {
    pub(crate) buffer: wgpu::Buffer,
    home: Home,
    /// An upload's bytes, counted while it lives.
    _held: Option<Held>,
}

/// Bytes of an upload, counted in [`Gpu::held_bytes`] while it lives.
pub(crate) struct Held {
    bytes: u64,
    counter: Arc<std::sync::atomic::AtomicU64>,
}

impl Drop for Held {
    fn drop(&mut self) {
        self.counter
            .fetch_sub(self.bytes, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Where a buffer goes when its last tensor is dropped.
enum Home {
    /// Back to the activation pool (its cached bind groups stay valid).
    Pool(Arc<BufferPool>),
    /// Freed: the bind groups cached with it go first.
    Own(Arc<BindCache>),
    /// Kept for a later input (its cached bind groups stay valid), else freed like `Own`.
    Input(Arc<InputPool>, Arc<BindCache>),
}

impl Drop for Storage {
    fn drop(&mut self) {
        match &self.home {
            Home::Pool(pool) => pool.give(self.buffer.clone()),
            Home::Own(binds) => binds.forget(Resource::Buffer(self.buffer.clone())),
            Home::Input(inputs, binds) => {
                if let Some(b) = inputs.give_input(self.buffer.clone()) {
                    binds.forget(Resource::Buffer(b));
                }
            }
        }
    }
}

/// A weight texture's view; dropping it drops the bind groups cached with it.
pub struct TextureWeights {
    pub view: wgpu::TextureView,
    /// The texture itself, for copies into it (scratch textures, see scratch.rs).
    pub(crate) texture: wgpu::Texture,
    binds: Arc<BindCache>,
    /// Uploaded weights are counted while they live (scratch textures apart, see scratch.rs).
    _held: Option<Held>,
}

impl std::fmt::Debug for TextureWeights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TextureWeights")
            .field("view", &self.view)
            .finish()
    }
}

impl Drop for TextureWeights {
    fn drop(&mut self) {
        self.binds.forget(Resource::Texture(self.view.clone()));
    }
}

/// A tensor on the GPU: row-major `shape`, `dtype`, starting `offset` elements into its buffer.
#[derive(Clone)]
pub struct Tensor {
    pub(crate) storage: Arc<Storage>,
    pub shape: Vec<usize>,
    pub dtype: DType,
    /// Element offset into the buffer (views share the buffer of their parent).
    pub offset: usize,
}

impl std::fmt::Debug for Tensor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "Tensor({:?}, {:?}, +{})",
            self.shape, self.dtype, self.offset
        )
    }
}

impl Tensor {
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn buffer(&self) -> &wgpu::Buffer {
        &self.storage.buffer
    }
    /// Size of the last dimension (1 for a scalar).
    pub fn cols(&self) -> usize {
        self.shape.last().copied().unwrap_or(1)
    }
    /// Product of all but the last dimension.
    pub fn rows(&self) -> usize {
        self.numel() / self.cols().max(1)
    }
    /// Same data, new shape (same element count).
    pub fn reshape(&self, shape: &[usize]) -> Result<Tensor> {
        if shape.iter().product::<usize>() != self.numel() {
            return Err(Error::shape(format!(
                "cannot reshape {:?} to {shape:?}",
                self.shape
            )));
        }
        Ok(Tensor {
            shape: shape.to_vec(),
            ..self.clone()
        })
    }
    /// Rows `start..start+len` of a tensor viewed as (rows, cols), without a copy.
    pub fn rows_view(&self, start: usize, len: usize) -> Result<Tensor> {
        if start + len > self.rows() {
            return Err(Error::shape(format!(
                "rows {start}..{} out of {:?}",
                start + len,
                self.shape
            )));
        }
        Ok(Tensor {
            shape: vec![len, self.cols()],
            offset: self.offset + start * self.cols(),
            ..self.clone()
        })
    }
}

impl Gpu {
    /// A pooled activation tensor (contents undefined).
    pub fn alloc(&self, shape: &[usize], dtype: DType) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let bytes = dtype.bytes(n);
        self.check_size("activation", bytes)?;
        if self.poison.load(std::sync::atomic::Ordering::Relaxed) {
            let size = padded(bytes);
            let nan = vec![0x7fc0_0000u32; (size / 4) as usize];
            let buffer = self
                .device
                .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("poisoned"),
                    contents: bytemuck::cast_slice(&nan),
                    usage: USAGE,
                });
            return Ok(Tensor {
                storage: Arc::new(Storage {
                    buffer,
                    home: Home::Own(self.binds.clone()),
                    _held: None,
                }),
                shape: shape.to_vec(),
                dtype,
                offset: 0,
            });
        }
        let buffer = self.pool.take(&self.device, bytes);
        Ok(Tensor {
            storage: Arc::new(Storage {
                buffer,
                home: Home::Pool(self.pool.clone()),
                _held: None,
            }),
            shape: shape.to_vec(),
            dtype,
            offset: 0,
        })
    }

    pub(crate) fn check_size(&self, name: &str, bytes: u64) -> Result<()> {
        let limit = self.max_binding();
        if bytes > limit {
            return Err(Error::TooLarge {
                name: name.to_string(),
                bytes,
                limit,
            });
        }
        Ok(())
    }

    /// Uploads a per-call input (a frame, token ids, a mask) into a buffer kept for later
    /// inputs of its size class: a call made again binds the same buffer (inputs.rs says when
    /// one may be written again). Weights go through [`Gpu::upload_bytes`], whose buffers are
    /// freed with their model.
    pub fn input_bytes(
        &self,
        name: &str,
        bytes: &[u8],
        shape: &[usize],
        dtype: DType,
    ) -> Result<Tensor> {
        self.check_lost()?;
        let mut data = self.padded_upload(name, bytes, shape, dtype)?;
        let size = bucket(bytes.len() as u64);
        let buffer = self.inputs.take_input(size).unwrap_or_else(|| {
            self.inputs
                .input_bytes
                .fetch_add(size, std::sync::atomic::Ordering::Relaxed);
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("input"),
                size,
                usage: USAGE,
                mapped_at_creation: false,
            })
        });
        if self.poison.load(std::sync::atomic::Ordering::Relaxed) {
            // Past the tensor's own 16-byte padding: NaN, so a kernel reading there fails.
            let data = data.to_mut();
            let own = data.len();
            data.resize(size as usize, 0);
            for w in data[own..].chunks_exact_mut(4) {
                w.copy_from_slice(&0x7fc0_0000u32.to_le_bytes());
            }
        }
        self.write_staged(&buffer, &data)?;
        Ok(Tensor {
            storage: Arc::new(Storage {
                buffer,
                home: Home::Input(self.inputs.clone(), self.binds.clone()),
                _held: None,
            }),
            shape: shape.to_vec(),
            dtype,
            offset: 0,
        })
    }

    /// Writes `data` to the start of `buffer` before the next submission: through the
    /// staging chunks where it fits one (staging.rs), else through `queue.write_buffer`.
    pub(crate) fn write_staged(&self, buffer: &wgpu::Buffer, data: &[u8]) -> Result<()> {
        if super::staging::Staging::stages(data.len() as u64) {
            self.staging
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .write(&self.device, buffer, data)
        } else {
            self.queue.write_buffer(buffer, 0, data);
            Ok(())
        }
    }

    /// Submits the writes staged since the last submission (no commands of its own).
    fn queue_submit_empty(&self) {
        self.staging
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .submit(&self.queue, []);
    }

    /// Submits `commands` after the writes staged since the last submission.
    pub(crate) fn queue_submit(&self, commands: wgpu::CommandBuffer) {
        self.staging
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .submit(&self.queue, [commands]);
    }

    pub fn input_f32(&self, name: &str, data: &[f32], shape: &[usize]) -> Result<Tensor> {
        self.input_bytes(name, bytemuck::cast_slice(data), shape, DType::F32)
    }

    pub fn input_u32(&self, name: &str, data: &[u32], shape: &[usize]) -> Result<Tensor> {
        self.input_bytes(name, bytemuck::cast_slice(data), shape, DType::U32)
    }

    /// Uploads raw bytes into a buffer of its own, freed when its last tensor drops (weights
    /// and tables made at load; per-call inputs go through [`Gpu::input_bytes`]).
    pub fn upload_bytes(
        &self,
        name: &str,
        bytes: &[u8],
        shape: &[usize],
        dtype: DType,
    ) -> Result<Tensor> {
        self.check_lost()?;
        let data = self.padded_upload(name, bytes, shape, dtype)?;
        let buffer = self
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some(name),
                contents: &data,
                usage: USAGE,
            });
        let held = self.count_upload(data.len() as u64)?;
        Ok(Tensor {
            storage: Arc::new(Storage {
                buffer,
                home: Home::Own(self.binds.clone()),
                _held: Some(held),
            }),
            shape: shape.to_vec(),
            dtype,
            offset: 0,
        })
    }

    /// Counts `bytes` of weights uploaded; once [`Gpu::set_upload_flush`]'s bytes (256 MiB by
    /// default) are waiting for a submission, submits them without waiting and frees the
    /// staging memory of uploads the queue has finished. So the driver copies the weights in
    /// while the model loads, not all at its first forward, and the staging memory peaks lower.
    /// Waiting for each flush would make the load slower.
    fn count_upload(&self, bytes: u64) -> Result<Held> {
        use std::sync::atomic::Ordering::Relaxed;
        self.held.fetch_add(bytes, Relaxed);
        let held = Held {
            bytes,
            counter: self.held.clone(),
        };
        if self.unflushed.fetch_add(bytes, Relaxed) + bytes >= self.upload_flush.load(Relaxed) {
            self.unflushed.store(0, Relaxed);
            self.upload_flushes.fetch_add(1, Relaxed);
            self.queue_submit_empty();
            self.device
                .poll(wgpu::PollType::Poll)
                .map_err(|e| Error::DeviceLost(e.to_string()))?;
        }
        Ok(held)
    }

    /// `bytes` checked against `shape` and the binding limit, zero-padded to 16-byte words.
    /// Borrowed where `bytes` is whole words already (a frame, most weights): no copy.
    fn padded_upload<'a>(
        &self,
        name: &str,
        bytes: &'a [u8],
        shape: &[usize],
        dtype: DType,
    ) -> Result<std::borrow::Cow<'a, [u8]>> {
        let n: usize = shape.iter().product();
        if dtype.bytes(n) != bytes.len() as u64 {
            return Err(Error::shape(format!(
                "`{name}`: {} bytes for shape {shape:?} {dtype:?}",
                bytes.len()
            )));
        }
        self.check_size(name, bytes.len() as u64)?;
        let len = padded(bytes.len() as u64) as usize;
        if len == bytes.len() {
            return Ok(std::borrow::Cow::Borrowed(bytes));
        }
        let mut data = bytes.to_vec();
        data.resize(len, 0);
        Ok(std::borrow::Cow::Owned(data))
    }

    /// Whether a `width` x `height` texture fits the adapter's 2D texture limit.
    pub fn texture_fits(&self, width: usize, height: usize) -> bool {
        let max = self.limits.max_texture_dimension_2d as usize;
        (1..=max).contains(&width) && (1..=max).contains(&height)
    }

    /// Uploads `bytes` (row-major, 16 bytes per texel) as a `width` x `height` Rgba32Uint
    /// texture, read in kernels as `texture_storage_2d<rgba32uint, read>`
    /// ([`super::BindKind::TextureU32`]; needs [`super::Caps::storage_texture`]).
    pub fn upload_texture_u32x4(
        &self,
        name: &str,
        bytes: &[u8],
        width: usize,
        height: usize,
    ) -> Result<TextureWeights> {
        if bytes.len() != width * height * 16 {
            return Err(Error::shape(format!(
                "`{name}`: {} bytes for a {width}x{height} texture of 16-byte texels",
                bytes.len()
            )));
        }
        let (texture, size) = self.create_texture_u32x4(
            name,
            width,
            height,
            wgpu::TextureUsages::STORAGE_BINDING | wgpu::TextureUsages::COPY_DST,
        )?;
        self.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            bytes,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(width as u32 * 16),
                rows_per_image: Some(height as u32),
            },
            size,
        );
        let held = self.count_upload(bytes.len() as u64)?;
        Ok(TextureWeights {
            view: texture.create_view(&wgpu::TextureViewDescriptor::default()),
            texture,
            binds: self.binds.clone(),
            _held: Some(held),
        })
    }

    /// A `width` x `height` Rgba32Uint texture with `usage`, its contents undefined.
    pub(crate) fn empty_texture_u32x4(
        &self,
        name: &str,
        width: usize,
        height: usize,
        usage: wgpu::TextureUsages,
    ) -> Result<TextureWeights> {
        let (texture, _) = self.create_texture_u32x4(name, width, height, usage)?;
        Ok(TextureWeights {
            view: texture.create_view(&wgpu::TextureViewDescriptor::default()),
            texture,
            binds: self.binds.clone(),
            _held: None,
        })
    }

    fn create_texture_u32x4(
        &self,
        name: &str,
        width: usize,
        height: usize,
        usage: wgpu::TextureUsages,
    ) -> Result<(wgpu::Texture, wgpu::Extent3d)> {
        if !self.caps.storage_texture {
            return Err(Error::Gpu(format!(
                "texture `{name}`: the adapter has no read-only Rgba32Uint storage textures"
            )));
        }
        if !self.texture_fits(width, height) {
            let limit = self.limits.max_texture_dimension_2d as u64;
            return Err(Error::TooLarge {
                name: format!("texture `{name}` ({width}x{height} texels)"),
                bytes: width.max(height) as u64,
                limit,
            });
        }
        let size = wgpu::Extent3d {
            width: width as u32,
            height: height as u32,
            depth_or_array_layers: 1,
        };
        let texture = self.device.create_texture(&wgpu::TextureDescriptor {
            label: Some(name),
            size,
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba32Uint,
            usage,
            view_formats: &[],
        });
        Ok((texture, size))
    }

    pub fn upload_f32(&self, name: &str, data: &[f32], shape: &[usize]) -> Result<Tensor> {
        self.upload_bytes(name, bytemuck::cast_slice(data), shape, DType::F32)
    }

    pub fn upload_u32(&self, name: &str, data: &[u32], shape: &[usize]) -> Result<Tensor> {
        self.upload_bytes(name, bytemuck::cast_slice(data), shape, DType::U32)
    }

    /// Reads a tensor back (one submit + wait). Inside a forward, prefer [`super::Graph::read`].
    pub fn read_f32(self: &Arc<Self>, t: &Tensor) -> Result<Vec<f32>> {
        let mut g = self.graph();
        let h = g.read(t);
        let out = g.submit()?;
        Ok(out.f32(h))
    }

    pub fn read_u32(self: &Arc<Self>, t: &Tensor) -> Result<Vec<u32>> {
        let mut g = self.graph();
        let h = g.read(t);
        let out = g.submit()?;
        Ok(out.u32(h))
    }
}

impl Tensor {
    /// The same buffer seen from `extra` elements further in, with a new shape (for writing
    /// into a region of a larger tensor, e.g. rows 1.. of every sequence).
    pub fn offset_view(&self, extra: usize, shape: &[usize]) -> Tensor {
        Tensor {
            shape: shape.to_vec(),
            offset: self.offset + extra,
            ..self.clone()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    #[test]
    fn buckets_round_up() {
        assert_eq!(bucket(1), 16);
        assert_eq!(bucket(17), 32);
        assert_eq!(bucket(1000), 1024);
        assert_eq!(bucket((1 << 20) + 1), 2 << 20);
    }
}
