//! Compute pipelines, built once per (kernel, entry point, specialization) and cached.
//! A source is an embedded kernel or one generated once per kernel choice from its template
//! (ops/template.rs); a specialization is a set of WGSL `override` constants. What a pipeline
//! compiles is its source as it stands: nothing edits it here.

use super::Gpu;
use crate::error::{Error, Result};
use hashbrown::{Equivalent, HashMap};
use std::hash::{Hash, Hasher};
use std::sync::{Arc, Mutex};

/// How a kernel binding is used. Bindings are numbered in order; the last is the uniform params.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BindKind {
    Read,
    ReadWrite,
    /// A read-only `texture_storage_2d<rgba32uint, read>` read with `textureLoad` (weights held
    /// as textures, see [`super::Gpu::upload_texture_u32x4`]).
    TextureU32,
    /// A write-only `texture_storage_2d<rgba32uint, write>` written with `textureStore`
    /// (scratch textures, see [`super::Gpu::scratch_texture`]).
    TextureWriteU32,
}

impl BindKind {
    pub fn is_texture(self) -> bool {
        matches!(self, BindKind::TextureU32 | BindKind::TextureWriteU32)
    }
}

/// A kernel: its WGSL source, entry point and storage bindings (a uniform params block is
/// always bound right after them).
#[derive(Clone, Copy, Debug)]
pub struct KernelDesc {
    pub name: &'static str,
    pub source: &'static str,
    pub entry: &'static str,
    pub bindings: &'static [BindKind],
}

/// Identity of a built pipeline: kernel, source text, entry point and specialization.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Key {
    name: &'static str,
    /// Address of the source text: generated sources of one kernel family get distinct keys.
    src: usize,
    entry: &'static str,
    consts: Vec<(&'static str, u64)>,
}

impl Key {
    pub(crate) fn of(k: &KernelDesc, consts: &[(&'static str, f64)]) -> Key {
        Key {
            name: k.name,
            src: k.source.as_ptr() as usize,
            entry: k.entry,
            consts: consts.iter().map(|(n, v)| (*n, v.to_bits())).collect(),
        }
    }
}

/// The parts of a [`Key`], hashed the same whether owned or borrowed.
fn hash_key<H: Hasher>(
    h: &mut H,
    name: &str,
    src: usize,
    entry: &str,
    consts: impl ExactSizeIterator<Item = (&'static str, u64)>,
) {
    (name, src, entry, consts.len()).hash(h);
    consts.for_each(|c| c.hash(h));
}

impl Hash for Key {
    fn hash<H: Hasher>(&self, h: &mut H) {
        hash_key(
            h,
            self.name,
            self.src,
            self.entry,
            self.consts.iter().copied(),
        );
    }
}

/// A dispatch's [`Key`] by reference: every recorded dispatch looks its pipeline up, and
/// building a key allocates.
struct KeyRef<'a> {
    k: &'a KernelDesc,
    consts: &'a [(&'static str, f64)],
}

impl Hash for KeyRef<'_> {
    fn hash<H: Hasher>(&self, h: &mut H) {
        hash_key(
            h,
            self.k.name,
            self.k.source.as_ptr() as usize,
            self.k.entry,
            self.consts.iter().map(|(n, v)| (*n, v.to_bits())),
        );
    }
}

impl Equivalent<Key> for KeyRef<'_> {
    fn equivalent(&self, key: &Key) -> bool {
        key.name == self.k.name
            && key.src == self.k.source.as_ptr() as usize
            && key.entry == self.k.entry
            && key.consts.len() == self.consts.len()
            && key
                .consts
                .iter()
                .zip(self.consts)
                .all(|(a, b)| a.0 == b.0 && a.1 == b.1.to_bits())
    }
}

pub(crate) struct Built {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

#[derive(Default)]
pub(crate) struct PipelineCache {
    map: Mutex<HashMap<Key, Arc<Built>>>,
}

impl Gpu {
    /// The pipeline for `k` if it was built already.
    pub(crate) fn cached_pipeline(
        &self,
        k: &KernelDesc,
        consts: &[(&'static str, f64)],
    ) -> Option<Arc<Built>> {
        self.pipelines
            .map
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&KeyRef { k, consts })
            .cloned()
    }

    /// The pipeline for `k` with override constants `consts`.
    pub(crate) fn pipeline(
        &self,
        k: &KernelDesc,
        consts: &[(&'static str, f64)],
    ) -> Result<Arc<Built>> {
        let key = Key::of(k, consts);
        if let Some(b) = self
            .pipelines
            .map
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&key)
        {
            return Ok(b.clone());
        }
        let src = k.source;
        let log = self.log_pipelines;
        let (t0, bytes) = (std::time::Instant::now(), src.len());
        let module = self
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some(k.name),
                source: wgpu::ShaderSource::Wgsl(src.into()),
            });
        let mut entries: Vec<wgpu::BindGroupLayoutEntry> = k
            .bindings
            .iter()
            .enumerate()
            .map(|(i, kind)| wgpu::BindGroupLayoutEntry {
                binding: i as u32,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: match kind {
                    BindKind::TextureU32 | BindKind::TextureWriteU32 => {
                        wgpu::BindingType::StorageTexture {
                            access: if *kind == BindKind::TextureU32 {
                                wgpu::StorageTextureAccess::ReadOnly
                            } else {
                                wgpu::StorageTextureAccess::WriteOnly
                            },
                            format: wgpu::TextureFormat::Rgba32Uint,
                            view_dimension: wgpu::TextureViewDimension::D2,
                        }
                    }
                    _ => wgpu::BindingType::Buffer {
                        ty: wgpu::BufferBindingType::Storage {
                            read_only: *kind == BindKind::Read,
                        },
                        has_dynamic_offset: false,
                        min_binding_size: None,
                    },
                },
                count: None,
            })
            .collect();
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: k.bindings.len() as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            // A dynamic offset: the parameters of every dispatch share one arena (see bind.rs).
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: true,
                min_binding_size: None,
            },
            count: None,
        });
        let layout = self
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some(k.name),
                entries: &entries,
            });
        let pl = self
            .device
            .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(k.name),
                bind_group_layouts: &[Some(&layout)],
                immediate_size: 0,
            });
        let pipeline = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(k.name),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(k.entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: consts,
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            });
        self.check()
            .map_err(|e| Error::Gpu(format!("building kernel `{}::{}`: {e}", k.name, k.entry)))?;
        if log {
            eprintln!(
                "[moto] built pipeline `{}` {consts:?} ({bytes} bytes of WGSL) in {:.0} ms",
                k.name,
                t0.elapsed().as_secs_f64() * 1e3
            );
        }
        let built = Arc::new(Built { pipeline, layout });
        self.pipelines
            .map
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(key, built.clone());
        Ok(built)
    }

    /// Number of distinct pipelines built so far.
    pub fn pipeline_count(&self) -> usize {
        self.pipelines
            .map
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::hash::BuildHasher;

    /// Every recorded dispatch looks its pipeline up by a borrowed key: hashed unlike the owned
    /// key, every lookup would miss and rebuild the pipeline's key at submit.
    #[test]
    fn a_borrowed_key_hashes_and_compares_as_its_owned_key() {
        let k = KernelDesc {
            name: "k",
            source: "src",
            entry: "main",
            bindings: &[],
        };
        let hasher = hashbrown::DefaultHashBuilder::default();
        for consts in [vec![], vec![("TM", 4.0), ("HAS_BIAS", 1.0)]] {
            let owned = Key::of(&k, &consts);
            let borrowed = KeyRef {
                k: &k,
                consts: &consts,
            };
            assert_eq!(hasher.hash_one(&owned), hasher.hash_one(&borrowed));
            assert!(borrowed.equivalent(&owned));
            let other = [("TM", 8.0), ("HAS_BIAS", 1.0)];
            assert!(!KeyRef {
                k: &k,
                consts: &other,
            }
            .equivalent(&owned));
        }
    }
}
