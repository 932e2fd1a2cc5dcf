//! Buffers of per-call inputs (frames, token ids, masks) and of readbacks, kept across calls.
//!
//! A policy step uploads its frame and ids and reads its actions back. New buffers for them on
//! every call cost a device allocation each, new bind groups, and a sweep of the bind-group
//! cache when they are dropped (bind.rs): together about a sixth of the host time of a small
//! submission on lavapipe. Reused, they find their bind groups cached.
//!
//! An input's write lands before the next submission (staging.rs). A buffer freed while a
//! graph is being recorded may be bound in that graph; written with a new input before that
//! graph is submitted, the graph would read the new data. So a freed input buffer waits until
//! every graph that was open when it was freed has been submitted or dropped. Readback buffers
//! need no such wait: they come back after their data was copied out.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Mutex;

/// Free bytes kept per kind (inputs, readbacks); past it a freed buffer is dropped.
const KEEP_BYTES: u64 = 64 << 20;

#[derive(Default)]
struct OpenGraphs {
    /// Id the next graph gets.
    next: u64,
    open: BTreeSet<u64>,
}

#[derive(Default)]
struct Free {
    /// By size: each free buffer with the id of the next graph at the time it was freed (it
    /// may be written again once no open graph has an id below that).
    by_size: HashMap<u64, BTreeMap<wgpu::Buffer, u64>>,
    bytes: u64,
}

impl Free {
    /// The lowest free buffer of `size` freed before every graph in `open` began.
    #[allow(clippy::mutable_key_type)] // a wgpu::Buffer orders by its id, which never changes
    fn take(&mut self, size: u64, open: &BTreeSet<u64>) -> Option<wgpu::Buffer> {
        let oldest = open.first().copied().unwrap_or(u64::MAX);
        let free = self.by_size.get_mut(&size)?;
        let buf = free
            .iter()
            .find(|(_, &freed)| freed <= oldest)
            .map(|(b, _)| b.clone())?;
        free.remove(&buf);
        self.bytes -= size;
        Some(buf)
    }

    fn give(&mut self, buf: wgpu::Buffer, freed: u64) -> Option<wgpu::Buffer> {
        if self.bytes + buf.size() > KEEP_BYTES {
            return Some(buf);
        }
        self.bytes += buf.size();
        self.by_size
            .entry(buf.size())
            .or_default()
            .insert(buf, freed);
        None
    }
}

#[derive(Default)]
pub(crate) struct InputPool {
    graphs: Mutex<OpenGraphs>,
    inputs: Mutex<Free>,
    readbacks: Mutex<Free>,
    /// Bytes of input buffers alive (free or in use).
    pub(crate) input_bytes: std::sync::atomic::AtomicU64,
}

impl InputPool {
    /// A graph begins recording: returns its id.
    pub(crate) fn open(&self) -> u64 {
        let mut g = self.graphs.lock().unwrap_or_else(|p| p.into_inner());
        let id = g.next;
        g.next += 1;
        g.open.insert(id);
        id
    }

    /// A graph was submitted or dropped.
    pub(crate) fn close(&self, id: u64) {
        self.graphs
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .open
            .remove(&id);
    }

    /// A free input buffer of `size` that no open graph binds, if one is kept.
    pub(crate) fn take_input(&self, size: u64) -> Option<wgpu::Buffer> {
        let graphs = self.graphs.lock().unwrap_or_else(|p| p.into_inner());
        self.inputs
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take(size, &graphs.open)
    }

    /// Keeps a freed input buffer for a later input; returns it where too much is kept already.
    pub(crate) fn give_input(&self, buf: wgpu::Buffer) -> Option<wgpu::Buffer> {
        let freed = self.graphs.lock().unwrap_or_else(|p| p.into_inner()).next;
        let back = self
            .inputs
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .give(buf, freed);
        if let Some(b) = &back {
            self.input_bytes
                .fetch_sub(b.size(), std::sync::atomic::Ordering::Relaxed);
        }
        back
    }

    /// A free readback buffer of `size`, if one is kept.
    pub(crate) fn take_readback(&self, size: u64) -> Option<wgpu::Buffer> {
        self.readbacks
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take(size, &BTreeSet::new())
    }

    /// Keeps an unmapped readback buffer (dropped where too much is kept already).
    pub(crate) fn give_readback(&self, buf: wgpu::Buffer) {
        drop(
            self.readbacks
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .give(buf, 0),
        );
    }
}
