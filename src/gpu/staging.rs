//! Staging memory for the writes of a submission (per-call inputs, kernel parameters), kept
//! across submissions.
//!
//! `queue.write_buffer` in wgpu-core 30 makes a new staging buffer for every call and frees it
//! when the submission completes: a device allocation and a free per input and per parameter
//! upload, about 8% of the host time of a small policy step on lavapipe (gpu-allocator's
//! free-list search grows with the allocations a loaded model holds). Here writes go into
//! mapped chunks that are mapped again after their submission and reused. Each write records a
//! copy on a pending encoder, which the next submission runs before its own commands: a write
//! lands before the next submission, as with `queue.write_buffer`.
//!
//! Writes larger than a chunk still go through `queue.write_buffer` (their copy costs more than
//! the allocation), so memory kept here stays bounded.

use crate::error::{Error, Result};
use std::sync::{Arc, Mutex};

/// Bytes of one chunk; also the largest write staged here.
pub(crate) const CHUNK: u64 = 1 << 20;
/// Chunks kept free; more coming back (after a submission that needed many) are dropped.
const KEEP_CHUNKS: usize = 8;

#[derive(Default)]
pub(crate) struct Staging {
    /// Copies recorded since the last submission.
    pending: Option<wgpu::CommandEncoder>,
    /// The chunk being filled (mapped) and the bytes of it used.
    active: Option<(wgpu::Buffer, u64)>,
    /// Chunks filled since the last submission (unmapped at submit, mapped again after it).
    filled: Vec<wgpu::Buffer>,
    /// Mapped chunks ready to be filled; map callbacks put chunks back here.
    free: Arc<Mutex<Vec<wgpu::Buffer>>>,
    /// Chunks made so far (tests check that steady calls reuse theirs).
    pub(crate) made: u64,
}

impl Staging {
    /// Whether a write of `len` bytes is staged here (else it goes through `queue.write_buffer`).
    /// By size class, so every input buffer of one class takes the same path and two writes
    /// into one buffer land in the order they were made.
    pub(crate) fn stages(len: u64) -> bool {
        super::tensor::bucket(len) <= CHUNK
    }

    /// Records a copy of `bytes` (a multiple of 4, at most [`CHUNK`]) to the start of
    /// `target`, run before the next submission's commands.
    pub(crate) fn write(
        &mut self,
        device: &wgpu::Device,
        target: &wgpu::Buffer,
        bytes: &[u8],
    ) -> Result<()> {
        let len = bytes.len() as u64;
        if len == 0 {
            return Ok(());
        }
        debug_assert!(len.is_multiple_of(wgpu::COPY_BUFFER_ALIGNMENT) && len <= CHUNK);
        if self
            .active
            .as_ref()
            .is_none_or(|(_, used)| used + len > CHUNK)
        {
            if let Some((full, _)) = self.active.take() {
                full.unmap();
                self.filled.push(full);
            }
            let reused = self.free.lock().unwrap_or_else(|p| p.into_inner()).pop();
            let chunk = reused.unwrap_or_else(|| {
                self.made += 1;
                device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("staging"),
                    size: CHUNK,
                    usage: wgpu::BufferUsages::MAP_WRITE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: true,
                })
            });
            self.active = Some((chunk, 0));
        }
        let (chunk, used) = self.active.as_mut().expect("a chunk made active above");
        let at = *used;
        chunk
            .get_mapped_range_mut(at..at + len)
            .map_err(|e| Error::Gpu(format!("staging memory: {e}")))?
            .copy_from_slice(bytes);
        // Map alignment (8) for the next write's range.
        *used = (at + len).next_multiple_of(wgpu::MAP_ALIGNMENT);
        let encoder = self.pending.get_or_insert_with(|| {
            device.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("staged writes"),
            })
        });
        encoder.copy_buffer_to_buffer(chunk, at, target, 0, len);
        Ok(())
    }

    /// Submits the pending copies, then `commands`, in one queue submit, and maps the chunks
    /// they read again for later writes (ready after the next device poll).
    pub(crate) fn submit(
        &mut self,
        queue: &wgpu::Queue,
        commands: impl IntoIterator<Item = wgpu::CommandBuffer>,
    ) {
        if let Some((chunk, _)) = self.active.take() {
            chunk.unmap();
            self.filled.push(chunk);
        }
        let copies = self.pending.take().map(|e| e.finish());
        queue.submit(copies.into_iter().chain(commands));
        for chunk in self.filled.drain(..) {
            let free = self.free.clone();
            let back = chunk.clone();
            chunk.slice(..).map_async(wgpu::MapMode::Write, move |r| {
                let mut free = free.lock().unwrap_or_else(|p| p.into_inner());
                // A chunk whose map failed (a lost device) is dropped, not reused unmapped.
                if r.is_ok() && free.len() < KEEP_CHUNKS {
                    free.push(back);
                }
            });
        }
    }
}
