//! Bind groups kept across submissions, and the uniform arena their parameters live in.
//!
//! A forward run again binds the same buffers: weights, and activations the pool hands out in
//! the same order. Creating its bind groups again was a large share of the host time of a
//! submission on lavapipe, time a fast GPU spends waiting. So each
//! bind group is cached by its layout and resources, and the kernel parameters, which change
//! from call to call, sit in one persistent uniform arena bound with a dynamic offset.
//!
//! `KernelOverrides::no_bind_cache` (`moto bench --force no-bind-cache`) makes every bind
//! group anew, for an A/B.
//!
//! The arena is rewritten by every submission: its lock is held from the parameter upload to
//! the queue submit, so the writes of two graphs never interleave (a staged write lands in
//! queue order, after the previous submission's reads; staging.rs).

use super::pipeline::Built;
use crate::error::{Error, Result};
use hashbrown::{Equivalent, HashMap};
use std::sync::{Mutex, MutexGuard};

/// What one binding of a recorded dispatch holds (the identity of a buffer or texture view).
#[derive(Clone, PartialEq, Eq, Hash)]
pub(crate) enum Resource {
    Buffer(wgpu::Buffer),
    Texture(wgpu::TextureView),
}

#[derive(PartialEq, Eq, Hash)]
struct Key {
    layout: wgpu::BindGroupLayout,
    resources: Vec<Resource>,
    /// Bound size of the parameter block.
    params: u64,
}

/// A [`Key`] by reference, to look one up without cloning a dispatch's resources. Its derived
/// hash is the key's: a `Vec` hashes as its slice.
#[derive(Hash)]
struct KeyRef<'a> {
    layout: &'a wgpu::BindGroupLayout,
    resources: &'a [Resource],
    params: u64,
}

impl Equivalent<Key> for KeyRef<'_> {
    fn equivalent(&self, k: &Key) -> bool {
        *self.layout == k.layout
            && self.resources == k.resources.as_slice()
            && self.params == k.params
    }
}

struct Entry {
    group: wgpu::BindGroup,
    /// Submission that last used it.
    last: u64,
}

/// Submissions a bind group may go unused before it is dropped (groups of a buffer or texture
/// whose owner is dropped go at once, see [`BindCache::forget`]).
const KEEP_SUBMISSIONS: u64 = 32;
/// Past this many cached groups every unused one is dropped at once.
const MAX_GROUPS: usize = 1 << 14;

#[derive(Default)]
pub(crate) struct BindCache {
    inner: Mutex<Inner>,
    /// Resources dropped while `inner` was locked elsewhere: forgotten at the next lock.
    dropped: Mutex<Vec<Resource>>,
}

#[derive(Default)]
pub(crate) struct Inner {
    /// `MOTO_NO_BIND_CACHE=1`: a new bind group for every dispatch (an A/B of the cache).
    pub(crate) off: bool,
    arena: Option<wgpu::Buffer>,
    groups: HashMap<Key, Entry>,
    submissions: u64,
    /// Bind groups created / reused so far (tests and benchmarks read the hit rate).
    pub(crate) created: u64,
    pub(crate) reused: u64,
}

impl BindCache {
    pub(crate) fn new(off: bool) -> Self {
        BindCache {
            inner: Mutex::new(Inner {
                off,
                ..Default::default()
            }),
            dropped: Default::default(),
        }
    }

    /// Locks the cache and arena for one submission (held until after its queue submit).
    pub(crate) fn lock(&self) -> MutexGuard<'_, Inner> {
        let mut inner = self.inner.lock().unwrap_or_else(|p| p.into_inner());
        let dropped = std::mem::take(&mut *self.dropped.lock().unwrap_or_else(|p| p.into_inner()));
        inner.forget(&dropped);
        inner
    }

    /// Drops the cached groups that bind `r`, a buffer or texture whose owner is gone: a group
    /// would keep it alive, and a model dropped to load another must free its memory first.
    pub(crate) fn forget(&self, r: Resource) {
        match self.inner.try_lock() {
            Ok(mut inner) => inner.forget(&[r]),
            Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner().forget(&[r]),
            // Locked by a submission (perhaps this thread's): forgotten at the next lock.
            Err(std::sync::TryLockError::WouldBlock) => self
                .dropped
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .push(r),
        }
    }
}

/// Bound size of a parameter block of `len` bytes.
pub(crate) fn params_size(len: usize) -> u64 {
    (len as u64).div_ceil(16).max(1) * 16
}

impl Inner {
    pub(crate) fn cached(&self) -> usize {
        self.groups.len()
    }

    /// Drops the cached groups that bind any of `gone`.
    fn forget(&mut self, gone: &[Resource]) {
        if !gone.is_empty() {
            self.groups
                .retain(|k, _| !k.resources.iter().any(|r| gone.contains(r)));
        }
    }

    /// Uploads every dispatch's parameters into the arena (grown where they do not fit, which
    /// drops the cached groups bound to the old one) and returns each one's dynamic offset.
    pub(crate) fn write_params<'a>(
        &mut self,
        gpu: &super::Gpu,
        params: impl Iterator<Item = &'a [u8]>,
    ) -> Result<Vec<u32>> {
        let align = gpu.limits.min_uniform_buffer_offset_alignment.max(16) as usize;
        let mut bytes = Vec::new();
        let mut offsets = Vec::new();
        for p in params {
            let off = bytes.len();
            offsets.push(u32::try_from(off).map_err(|_| {
                Error::Gpu("kernel parameters of one submission pass 4 GiB".into())
            })?);
            bytes.extend_from_slice(p);
            bytes.resize(
                (off + params_size(p.len()) as usize).next_multiple_of(align),
                0,
            );
        }
        let need = (bytes.len() as u64).max(16);
        if self.arena.as_ref().is_none_or(|a| a.size() < need) {
            let size = need.next_power_of_two().max(64 << 10);
            self.groups.clear();
            self.arena = Some(gpu.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("params"),
                size,
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
                mapped_at_creation: false,
            }));
        }
        gpu.write_staged(self.arena.as_ref().expect("arena made above"), &bytes)?;
        Ok(offsets)
    }

    /// The bind group of `resources` (in binding order) plus the arena window of `params_len`
    /// bytes, for `built`'s layout: the cached one, else a new one, kept where `keep` (not on
    /// a NaN-poisoned test device, where every activation is a fresh buffer that a cached
    /// group would keep alive).
    pub(crate) fn group(
        &mut self,
        device: &wgpu::Device,
        built: &Built,
        resources: &[Resource],
        params_len: usize,
        label: &str,
        keep: bool,
    ) -> wgpu::BindGroup {
        let params = params_size(params_len);
        let now = self.submissions;
        if let Some(e) = self.groups.get_mut(&KeyRef {
            layout: &built.layout,
            resources,
            params,
        }) {
            e.last = now;
            self.reused += 1;
            return e.group.clone();
        }
        let arena = self.arena.as_ref().expect("write_params runs first");
        let mut entries: Vec<wgpu::BindGroupEntry> = resources
            .iter()
            .enumerate()
            .map(|(i, r)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: match r {
                    Resource::Buffer(b) => b.as_entire_binding(),
                    Resource::Texture(v) => wgpu::BindingResource::TextureView(v),
                },
            })
            .collect();
        entries.push(wgpu::BindGroupEntry {
            binding: resources.len() as u32,
            resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                buffer: arena,
                offset: 0,
                size: wgpu::BufferSize::new(params),
            }),
        });
        let group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some(label),
            layout: &built.layout,
            entries: &entries,
        });
        self.created += 1;
        if keep && !self.off {
            self.groups.insert(
                Key {
                    layout: built.layout.clone(),
                    resources: resources.to_vec(),
                    params,
                },
                Entry {
                    group: group.clone(),
                    last: now,
                },
            );
        }
        group
    }

    /// Ends a submission: drops the groups unused for [`KEEP_SUBMISSIONS`] submissions (swept
    /// every so often), or every group not used now once there are too many.
    pub(crate) fn submitted(&mut self) {
        let now = self.submissions;
        self.submissions += 1;
        if self.groups.len() > MAX_GROUPS {
            self.groups.retain(|_, e| e.last == now);
        } else if now.is_multiple_of(KEEP_SUBMISSIONS) {
            self.groups.retain(|_, e| e.last + KEEP_SUBMISSIONS > now);
        }
    }
}
