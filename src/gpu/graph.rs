//! A [`Graph`] records the dispatches of a forward pass, then encodes them into one compute
//! pass and submits once; only the tensors asked for with [`Graph::read`] come back.
//!
//! Kernel parameters of all dispatches go into one uniform arena at submit time, bound with a
//! dynamic offset, and every binding is a whole buffer (element offsets travel in the
//! parameters): recording a dispatch allocates nothing on the GPU, and a forward run again
//! finds its bind groups cached (bind.rs).

use super::bind::Resource;
use super::pipeline::{Built, KernelDesc, Key};
use super::tensor::Tensor;
use super::Gpu;
use crate::error::{Error, Result};
use std::sync::Arc;
use std::time::Instant;

/// What a kernel binding is bound to.
#[derive(Clone, Copy)]
pub enum Binding<'a> {
    T(&'a Tensor),
    /// A texture, for a [`super::BindKind::TextureU32`] or [`super::BindKind::TextureWriteU32`] binding.
    Tex(&'a wgpu::TextureView),
    /// An optional input the kernel does not read in this specialization.
    None,
}

struct Dispatch {
    built: Slot,
    /// Its bindings in the graph's `resources`, its parameter block in the graph's `params`
    /// (one allocation per graph, not two per dispatch).
    resources: std::ops::Range<usize>,
    params: std::ops::Range<usize>,
    groups: [u32; 3],
    label: &'static str,
}

/// A queue copy out of a buffer, encoded between the passes of the dispatches recorded before
/// and after it (see [`Graph::copy_to_texture`], [`Graph::copy_buffer`]).
struct QueuedCopy {
    /// Dispatches recorded before it.
    before: usize,
    buffer: wgpu::Buffer,
    offset: u64,
    to: CopyTarget,
}

enum CopyTarget {
    /// `rows` rows of `width` texels, `row_bytes` apart in the buffer, from texture row `dst_row` on.
    Texture {
        texture: wgpu::Texture,
        row_bytes: u32,
        width: u32,
        rows: u32,
        dst_row: u32,
    },
    /// `size` bytes from byte `offset` of another buffer on.
    Buffer {
        buffer: wgpu::Buffer,
        offset: u64,
        size: u64,
    },
}

impl QueuedCopy {
    fn encode(&self, encoder: &mut wgpu::CommandEncoder) {
        match &self.to {
            CopyTarget::Texture {
                texture,
                row_bytes,
                width,
                rows,
                dst_row,
            } => encoder.copy_buffer_to_texture(
                wgpu::TexelCopyBufferInfo {
                    buffer: &self.buffer,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: self.offset,
                        bytes_per_row: Some(*row_bytes),
                        rows_per_image: None,
                    },
                },
                wgpu::TexelCopyTextureInfo {
                    texture,
                    mip_level: 0,
                    origin: wgpu::Origin3d {
                        x: 0,
                        y: *dst_row,
                        z: 0,
                    },
                    aspect: wgpu::TextureAspect::All,
                },
                wgpu::Extent3d {
                    width: *width,
                    height: *rows,
                    depth_or_array_layers: 1,
                },
            ),
            CopyTarget::Buffer {
                buffer,
                offset,
                size,
            } => encoder.copy_buffer_to_buffer(&self.buffer, self.offset, buffer, *offset, *size),
        }
    }
}

/// A dispatch's pipeline: cached already, or one of the graph's pending kernels (built in
/// parallel at submit, so a model's first forward compiles its kernels on every core).
enum Slot {
    Ready(Arc<Built>),
    Pending(usize),
}

/// A kernel specialization first seen by this graph.
struct PendingKernel {
    key: Key,
    kernel: KernelDesc,
    consts: Vec<(&'static str, f64)>,
}

/// Time of one recorded dispatch, from timestamp queries (or host timing without them).
#[derive(Clone, Debug)]
pub struct KernelTime {
    pub label: &'static str,
    pub ms: f64,
}

/// Handle to a readback requested with [`Graph::read`].
#[derive(Clone, Copy, Debug)]
pub struct ReadHandle(usize);

/// Bytes read back by [`Graph::submit`].
pub struct Outputs {
    data: Vec<Vec<u8>>,
}

impl Outputs {
    pub fn bytes(&self, h: ReadHandle) -> &[u8] {
        &self.data[h.0]
    }
    pub fn f32(&self, h: ReadHandle) -> Vec<f32> {
        bytemuck::pod_collect_to_vec(&self.data[h.0])
    }
    pub fn u32(&self, h: ReadHandle) -> Vec<u32> {
        bytemuck::pod_collect_to_vec(&self.data[h.0])
    }
}

pub struct Graph {
    pub gpu: Arc<Gpu>,
    dispatches: Vec<Dispatch>,
    /// Bindings and parameter blocks of every dispatch, in order.
    resources: Vec<Resource>,
    params: Vec<u8>,
    pending: Vec<PendingKernel>,
    copies: Vec<QueuedCopy>,
    reads: Vec<Tensor>,
    error: Option<Error>,
    /// When recording began (host time per forward, see `Gpu::host_ms`).
    created: Instant,
    /// Id among the device's open graphs (per-call input buffers freed while it is open are
    /// not written again before it is submitted, see inputs.rs).
    id: u64,
}

impl Drop for Graph {
    fn drop(&mut self) {
        self.gpu.inputs.close(self.id);
    }
}

impl Graph {
    pub(crate) fn new(gpu: Arc<Gpu>) -> Self {
        let id = gpu.inputs.open();
        Graph {
            gpu,
            dispatches: Vec::new(),
            resources: Vec::new(),
            params: Vec::new(),
            pending: Vec::new(),
            copies: Vec::new(),
            reads: Vec::new(),
            error: None,
            created: Instant::now(),
            id,
        }
    }

    /// Number of dispatches recorded so far.
    pub fn dispatch_count(&self) -> usize {
        self.dispatches.len()
    }

    /// Records one dispatch of `kernel` (specialized by the override constants `consts`) over `groups`
    /// workgroups, with `bindings` in binding order and `params` as the uniform block.
    /// Errors are kept and returned by `submit`, so model code can record without `?` noise.
    #[allow(clippy::too_many_arguments)]
    pub fn dispatch(
        &mut self,
        kernel: &KernelDesc,
        consts: &[(&'static str, f64)],
        bindings: &[Binding],
        params: &[u8],
        groups: [u32; 3],
    ) -> Result<()> {
        let r = self.try_dispatch(kernel, consts, bindings, params, groups);
        self.keep_error(r)
    }

    /// Keeps the first recording error for `submit` and hands `r` back.
    fn keep_error(&mut self, r: Result<()>) -> Result<()> {
        if let Err(e) = &r {
            if self.error.is_none() {
                self.error = Some(Error::Gpu(e.to_string()));
            }
        }
        r
    }

    fn try_dispatch(
        &mut self,
        kernel: &KernelDesc,
        consts: &[(&'static str, f64)],
        bindings: &[Binding],
        params: &[u8],
        groups: [u32; 3],
    ) -> Result<()> {
        if bindings.len() != kernel.bindings.len() {
            return Err(Error::Gpu(format!(
                "kernel `{}` takes {} bindings, got {}",
                kernel.name,
                kernel.bindings.len(),
                bindings.len()
            )));
        }
        let max = self.gpu.limits.max_compute_workgroups_per_dimension;
        if groups.iter().any(|&g| g > max) {
            return Err(Error::TooLarge {
                name: format!("dispatch of `{}` ({groups:?} workgroups)", kernel.name),
                bytes: *groups.iter().max().unwrap_or(&0) as u64,
                limit: max as u64,
            });
        }
        let built = match self.gpu.cached_pipeline(kernel, consts) {
            Some(b) => Slot::Ready(b),
            None => {
                let key = Key::of(kernel, consts);
                Slot::Pending(match self.pending.iter().position(|p| p.key == key) {
                    Some(i) => i,
                    None => {
                        self.pending.push(PendingKernel {
                            key,
                            kernel: *kernel,
                            consts: consts.to_vec(),
                        });
                        self.pending.len() - 1
                    }
                })
            }
        };
        let start = self.resources.len();
        for (i, (b, kind)) in bindings.iter().zip(kernel.bindings).enumerate() {
            self.resources.push(match (b, kind.is_texture()) {
                (Binding::T(t), false) => Resource::Buffer(t.buffer().clone()),
                (Binding::None, false) => Resource::Buffer(self.gpu.dummy.clone()),
                (Binding::Tex(v), true) => Resource::Texture((*v).clone()),
                _ => {
                    self.resources.truncate(start);
                    return Err(Error::Gpu(format!("kernel `{}`: binding {i} is a {kind:?} binding, bound to the wrong kind of resource", kernel.name)));
                }
            });
        }
        if groups.contains(&0) {
            self.resources.truncate(start);
            return Ok(()); // empty problem: nothing to run
        }
        let at = self.params.len();
        self.params.extend_from_slice(params);
        self.dispatches.push(Dispatch {
            built,
            resources: start..self.resources.len(),
            params: at..self.params.len(),
            groups,
            label: kernel.name,
        });
        Ok(())
    }

    /// Number of queue copies (into textures or buffers) recorded so far.
    pub fn copy_count(&self) -> usize {
        self.copies.len()
    }

    /// Records a copy of `rows` rows of `width` 16-byte texels from `src`'s buffer, starting at
    /// `src`'s offset with rows `row_bytes` apart, into `tex` from texel row `dst_row` on, to
    /// run after the dispatches recorded so far and before those recorded next (the compute
    /// pass is split there). `row_bytes` must be a multiple of 256 and the offset of 16 (wgpu's
    /// rules for buffer-to-texture copies). Errors are kept for `submit`, as with [`Graph::dispatch`].
    pub fn copy_to_texture(
        &mut self,
        src: &Tensor,
        row_bytes: u32,
        tex: &super::TextureWeights,
        width: u32,
        rows: u32,
        dst_row: u32,
    ) -> Result<()> {
        let offset = src.dtype.bytes(src.offset);
        let end = offset + row_bytes as u64 * rows.saturating_sub(1) as u64 + 16 * width as u64;
        let size = tex.texture.size();
        let r = if !row_bytes.is_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
            || !offset.is_multiple_of(16)
            || (16 * width) > row_bytes
        {
            Err(Error::shape(format!("texture copy: rows of {row_bytes} bytes from byte {offset} (rows must be multiples of 256 bytes holding {width} texels, the start a multiple of 16)")))
        } else if end > src.buffer().size() {
            Err(Error::shape(format!("texture copy: {rows} rows of {row_bytes} bytes from byte {offset} pass the end of a {}-byte buffer", src.buffer().size())))
        } else if width > size.width || dst_row as u64 + rows as u64 > size.height as u64 {
            Err(Error::shape(format!("texture copy: {rows} rows of {width} texels from row {dst_row} pass a {}x{} texture", size.width, size.height)))
        } else {
            let to = CopyTarget::Texture {
                texture: tex.texture.clone(),
                row_bytes,
                width,
                rows,
                dst_row,
            };
            self.copies.push(QueuedCopy {
                before: self.dispatches.len(),
                buffer: src.buffer().clone(),
                offset,
                to,
            });
            Ok(())
        };
        self.keep_error(r)
    }

    /// Records a copy of the first `n` elements of `src` (from its offset) over those of `dst`,
    /// a tensor of the same dtype in another buffer, to run between the dispatches recorded so
    /// far and those recorded next (the compute pass is split there): a memcpy on lavapipe,
    /// where a kernel reads a buffer at about 1 GB/s. Errors are kept for `submit`.
    pub fn copy_buffer(&mut self, src: &Tensor, dst: &Tensor, n: usize) -> Result<()> {
        let r = if src.dtype != dst.dtype || n > src.numel() || n > dst.numel() {
            Err(Error::shape(format!(
                "buffer copy of {n} elements from {:?} {:?} into {:?} {:?}",
                src.dtype, src.shape, dst.dtype, dst.shape
            )))
        } else if src.buffer() == dst.buffer() {
            Err(Error::shape("buffer copy within one buffer"))
        } else {
            let (offset, size) = (src.dtype.bytes(src.offset), src.dtype.bytes(n));
            let aligned = |v: u64| v.is_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT);
            if size > 0
                && !(aligned(offset) && aligned(dst.dtype.bytes(dst.offset)) && aligned(size))
            {
                Err(Error::shape(format!("buffer copy of {size} bytes from byte {offset}: offsets and size must be multiples of 4 bytes")))
            } else {
                if size > 0 {
                    let to = CopyTarget::Buffer {
                        buffer: dst.buffer().clone(),
                        offset: dst.dtype.bytes(dst.offset),
                        size,
                    };
                    self.copies.push(QueuedCopy {
                        before: self.dispatches.len(),
                        buffer: src.buffer().clone(),
                        offset,
                        to,
                    });
                }
                Ok(())
            }
        };
        self.keep_error(r)
    }

    /// Encodes the copies from `next` on that run before dispatch `at`; returns the next one.
    fn encode_copies(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        at: usize,
        mut next: usize,
    ) -> usize {
        while let Some(c) = self.copies.get(next).filter(|c| c.before <= at) {
            c.encode(encoder);
            next += 1;
        }
        next
    }

    /// Asks for `t` to be read back when the graph is submitted.
    pub fn read(&mut self, t: &Tensor) -> ReadHandle {
        self.reads.push(t.clone());
        ReadHandle(self.reads.len() - 1)
    }

    /// Builds the pending kernels, on up to one thread per core (wgpu devices are shareable;
    /// naga translation and the driver's compile run in parallel), and resolves every dispatch.
    /// The threads take the kernels from one queue, longest source first: lavapipe's build
    /// time grows faster than the source, and contiguous shares could leave one thread with
    /// both of the MAE's big kernels.
    fn resolve(&mut self) -> Result<Vec<Arc<Built>>> {
        let pending = std::mem::take(&mut self.pending);
        let built: Vec<Result<Arc<Built>>> = if pending.len() <= 1 {
            pending
                .iter()
                .map(|p| self.gpu.pipeline(&p.kernel, &p.consts))
                .collect()
        } else {
            let threads = self.gpu.pipeline_threads.min(pending.len());
            let gpu = &self.gpu;
            let mut order: Vec<usize> = (0..pending.len()).collect();
            order.sort_by_key(|&i| std::cmp::Reverse(pending[i].kernel.source.len()));
            let t0 = std::time::Instant::now();
            let next = std::sync::atomic::AtomicUsize::new(0);
            let done: Vec<Vec<(usize, Result<Arc<Built>>)>> = std::thread::scope(|sc| {
                let workers: Vec<_> = (0..threads)
                    .map(|_| {
                        sc.spawn(|| {
                            let mut mine = Vec::new();
                            while let Some(&i) =
                                order.get(next.fetch_add(1, std::sync::atomic::Ordering::Relaxed))
                            {
                                let p = &pending[i];
                                mine.push((i, gpu.pipeline(&p.kernel, &p.consts)));
                            }
                            mine
                        })
                    })
                    .collect();
                workers
                    .into_iter()
                    .map(|w| w.join().unwrap_or_default())
                    .collect()
            });
            if gpu.log_pipelines {
                eprintln!(
                    "[moto] built {} pipelines on {threads} threads in {:.0} ms",
                    pending.len(),
                    t0.elapsed().as_secs_f64() * 1e3
                );
            }
            let mut out: Vec<Option<Result<Arc<Built>>>> =
                (0..pending.len()).map(|_| None).collect();
            for (i, r) in done.into_iter().flatten() {
                out[i] = Some(r);
            }
            out.into_iter()
                .map(|o| {
                    o.unwrap_or_else(|| Err(Error::Gpu("pipeline build thread panicked".into())))
                })
                .collect()
        };
        let built = built.into_iter().collect::<Result<Vec<_>>>()?;
        Ok(self
            .dispatches
            .iter()
            .map(|d| match &d.built {
                Slot::Ready(b) => b.clone(),
                Slot::Pending(i) => built[*i].clone(),
            })
            .collect())
    }

    /// Uploads the parameters and finds or makes the bind group of every dispatch; returns
    /// them with their dynamic offsets into the arena. `binds` stays locked until the submit.
    fn bind_groups(
        &self,
        binds: &mut super::bind::Inner,
        built: &[Arc<Built>],
    ) -> Result<Vec<(wgpu::BindGroup, u32)>> {
        let gpu = &self.gpu;
        let offsets = binds.write_params(
            gpu,
            self.dispatches
                .iter()
                .map(|d| &self.params[d.params.clone()]),
        )?;
        let keep = !gpu.poison.load(std::sync::atomic::Ordering::Relaxed);
        Ok(self
            .dispatches
            .iter()
            .zip(built)
            .zip(offsets)
            .map(|((d, b), off)| {
                (
                    binds.group(
                        &gpu.device,
                        b,
                        &self.resources[d.resources.clone()],
                        d.params.len(),
                        d.label,
                        keep,
                    ),
                    off,
                )
            })
            .collect())
    }

    /// Readback buffers for the requested tensors (kept across submissions, see inputs.rs),
    /// with the copies into them recorded on `encoder`.
    fn staging(&self, encoder: &mut wgpu::CommandEncoder) -> Vec<(wgpu::Buffer, u64)> {
        self.reads
            .iter()
            .map(|t| {
                let bytes = t.dtype.bytes(t.numel()).div_ceil(4) * 4;
                let buf = Self::readback_buffer(&self.gpu, bytes);
                if bytes > 0 {
                    encoder.copy_buffer_to_buffer(
                        t.buffer(),
                        t.dtype.bytes(t.offset),
                        &buf,
                        0,
                        bytes,
                    );
                }
                (buf, t.dtype.bytes(t.numel()))
            })
            .collect()
    }

    /// A mappable buffer of at least `bytes`, kept across submissions (see inputs.rs;
    /// [`Graph::finish_reads`] gives it back).
    fn readback_buffer(gpu: &Gpu, bytes: u64) -> wgpu::Buffer {
        let size = super::tensor::bucket(bytes);
        gpu.inputs.take_readback(size).unwrap_or_else(|| {
            gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("readback"),
                size,
                usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            })
        })
    }

    fn finish_reads(gpu: &Gpu, staged: Vec<(wgpu::Buffer, u64)>) -> Result<Outputs> {
        let mut data = Vec::with_capacity(staged.len());
        for (buf, _) in &staged {
            buf.slice(..).map_async(wgpu::MapMode::Read, |_| {});
        }
        gpu.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::DeviceLost(e.to_string()))?;
        gpu.check()?;
        for (buf, len) in staged {
            {
                let view = buf
                    .slice(..)
                    .get_mapped_range()
                    .map_err(|e| Error::Gpu(e.to_string()))?;
                data.push(view[..len as usize].to_vec());
            }
            buf.unmap();
            gpu.inputs.give_readback(buf);
        }
        Ok(Outputs { data })
    }

    /// Adds this graph to the device's submission and dispatch counters (profiled or not).
    fn count(&self) {
        self.gpu
            .submissions
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        self.gpu.dispatched.fetch_add(
            self.dispatches.len() as u64,
            std::sync::atomic::Ordering::Relaxed,
        );
    }

    /// Encodes every recorded dispatch into one compute pass, submits once, waits, and returns
    /// the requested readbacks.
    pub fn submit(mut self) -> Result<Outputs> {
        if let Some(e) = self.error.take() {
            return Err(e);
        }
        if self.gpu.is_profiling() {
            let gpu = self.gpu.clone();
            let (out, times) = self.submit_profiled()?;
            if let Some(v) = gpu
                .profile
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .as_mut()
            {
                v.extend(times);
            }
            return Ok(out);
        }
        self.count();
        self.gpu.check()?;
        let built = self.resolve()?;
        let gpu = self.gpu.clone();
        let mut binds = gpu.binds.lock();
        let groups = self.bind_groups(&mut binds, &built)?;
        let mut encoder = self
            .gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("forward"),
            });
        // One compute pass, split where a texture copy sits between two dispatches.
        let n = self.dispatches.len();
        let (mut start, mut next) = (0, 0);
        loop {
            next = self.encode_copies(&mut encoder, start, next);
            let end = self.copies.get(next).map_or(n, |c| c.before);
            if end > start {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("forward"),
                    timestamp_writes: None,
                });
                let mut last: Option<&Arc<Built>> = None;
                for i in start..end {
                    let (d, b, (bg, off)) = (&self.dispatches[i], &built[i], &groups[i]);
                    // wgpu validates and encodes every set_pipeline, the same one again included.
                    if !last.is_some_and(|l| Arc::ptr_eq(l, b)) {
                        pass.set_pipeline(&b.pipeline);
                        last = Some(b);
                    }
                    pass.set_bind_group(0, bg, &[*off]);
                    pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
                }
            }
            if end >= n && next >= self.copies.len() {
                break;
            }
            start = end;
        }
        let staged = self.staging(&mut encoder);
        self.gpu.queue_submit(encoder.finish());
        binds.submitted();
        drop(binds);
        let host = self.created.elapsed().as_nanos() as u64;
        self.gpu
            .host_ns
            .fetch_add(host, std::sync::atomic::Ordering::Relaxed);
        Self::finish_reads(&self.gpu, staged)
    }

    /// Like [`Graph::submit`], but times every dispatch: with TIMESTAMP_QUERY each dispatch gets
    /// a pass of its own with begin/end timestamps; without it each dispatch is submitted and
    /// waited for separately and timed on the host (which includes submit overhead).
    pub fn submit_profiled(mut self) -> Result<(Outputs, Vec<KernelTime>)> {
        if let Some(e) = self.error.take() {
            return Err(e);
        }
        self.count();
        self.gpu.check()?;
        let built = self.resolve()?;
        let gpu = self.gpu.clone();
        // Held to the last submit: every chunk below reads this graph's parameters.
        let mut binds = gpu.binds.lock();
        let groups = self.bind_groups(&mut binds, &built)?;
        let mut times = Vec::with_capacity(self.dispatches.len());
        let mut next = 0; // the next texture copy to encode
        if gpu.caps.timestamp {
            const CHUNK: usize = 1024; // dispatches per query set (2 queries each)
            let period = gpu.queue.get_timestamp_period() as f64;
            for (ci, chunk) in self.dispatches.chunks(CHUNK).enumerate() {
                let n = chunk.len() as u32;
                let qs = gpu.device.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("profile"),
                    ty: wgpu::QueryType::Timestamp,
                    count: 2 * n,
                });
                let resolve = gpu.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("timestamps"),
                    size: 16 * n as u64,
                    usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                });
                let mut encoder =
                    gpu.device
                        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                            label: Some("profile"),
                        });
                for (i, d) in chunk.iter().enumerate() {
                    next = self.encode_copies(&mut encoder, ci * CHUNK + i, next);
                    let i = i as u32;
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(d.label),
                        timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                            query_set: &qs,
                            beginning_of_pass_write_index: Some(2 * i),
                            end_of_pass_write_index: Some(2 * i + 1),
                        }),
                    });
                    let (bg, off) = &groups[ci * CHUNK + i as usize];
                    pass.set_pipeline(&built[ci * CHUNK + i as usize].pipeline);
                    pass.set_bind_group(0, bg, &[*off]);
                    pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
                }
                encoder.resolve_query_set(&qs, 0..2 * n, &resolve, 0);
                let read = Self::readback_buffer(&gpu, 16 * n as u64);
                encoder.copy_buffer_to_buffer(&resolve, 0, &read, 0, 16 * n as u64);
                gpu.queue_submit(encoder.finish());
                let out = Self::finish_reads(&gpu, vec![(read, 16 * n as u64)])?;
                let ticks: Vec<u64> = bytemuck::pod_collect_to_vec(&out.data[0]);
                for (i, d) in chunk.iter().enumerate() {
                    let dt = ticks[2 * i + 1].saturating_sub(ticks[2 * i]) as f64 * period / 1e6;
                    times.push(KernelTime {
                        label: d.label,
                        ms: dt,
                    });
                }
            }
        } else {
            for (i, ((d, b), (bg, off))) in
                self.dispatches.iter().zip(&built).zip(&groups).enumerate()
            {
                let t0 = Instant::now();
                let mut encoder =
                    gpu.device
                        .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                            label: Some("profile"),
                        });
                next = self.encode_copies(&mut encoder, i, next);
                {
                    let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                        label: Some(d.label),
                        timestamp_writes: None,
                    });
                    pass.set_pipeline(&b.pipeline);
                    pass.set_bind_group(0, bg, &[*off]);
                    pass.dispatch_workgroups(d.groups[0], d.groups[1], d.groups[2]);
                }
                gpu.queue_submit(encoder.finish());
                gpu.device
                    .poll(wgpu::PollType::wait_indefinitely())
                    .map_err(|e| Error::DeviceLost(e.to_string()))?;
                times.push(KernelTime {
                    label: d.label,
                    ms: t0.elapsed().as_secs_f64() * 1e3,
                });
            }
        }
        let mut encoder = gpu
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("readback"),
            });
        self.encode_copies(&mut encoder, usize::MAX, next);
        let staged = self.staging(&mut encoder);
        gpu.queue_submit(encoder.finish());
        binds.submitted();
        drop(binds);
        Ok((Self::finish_reads(&gpu, staged)?, times))
    }
}
