//! GPU runtime: adapter choice, device with the limits the models need, tensors, pipeline cache,
//! and the [`Graph`] that records a whole forward pass into one submission.

mod adapter;
mod bind;
mod graph;
mod inputs;
pub mod lavapipe;
mod pipeline;
mod profile;
mod scratch;
mod staging;
mod subgroup_probe;
mod tensor;

pub use adapter::{describe_adapter, list_adapters, AdapterSpec};
pub use graph::{Binding, Graph, KernelTime, Outputs, ReadHandle};
pub use pipeline::{BindKind, KernelDesc};
pub use profile::{DeviceProfile, Family};
pub use scratch::Scratch;
pub use subgroup_probe::source as subgroup_probe_source;
pub use tensor::{DType, Tensor, TextureWeights};

use crate::error::{Error, Result};
use pipeline::PipelineCache;
use std::sync::{Arc, Mutex};
use tensor::BufferPool;

/// How to open the GPU. Every choice is explicit: the library reads no environment variable
/// (the CLI maps the few a user needs into these fields, see `cli/options.rs`).
#[derive(Clone, Debug, Default)]
pub struct GpuOptions {
    /// A spec like `vulkan`, `cpu`, `nvidia`, `vulkan:llvmpipe`, `discrete:#1` (see
    /// [`AdapterSpec`]); `None` prefers discrete > integrated > CPU.
    pub adapter: Option<String>,
    /// Turn optional features off.
    pub no_f16: bool,
    pub no_subgroup: bool,
    pub no_timestamp: bool,
    /// Keep matmul weights in f32 even where a folder stores f16 and the adapter has
    /// SHADER_F16 (the f16 kernels then never run).
    pub f32_weights: bool,
    /// Kernel choices forced for A/B comparisons (`moto bench --force`) and tests; the default
    /// forces nothing.
    pub kernels: KernelOverrides,
    /// CPU adapters: leave the driver's compute threads to the scheduler instead of pinning
    /// them one per CPU (see lavapipe/threads.rs).
    pub no_pin: bool,
    /// Threads that build a graph's new pipelines; `None`: one per core.
    pub pipeline_threads: Option<usize>,
    /// Print how long building pipelines took, per graph and per pipeline.
    pub log_pipelines: bool,
}

/// Optional adapter features in use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Caps {
    pub f16: bool,
    /// Subgroup size when SUBGROUP is on and the size is fixed (min == max), else `None`:
    /// the broadcast matmul needs to know the size when the shader is built.
    pub subgroup: Option<u32>,
    pub timestamp: bool,
    /// Read-only Rgba32Uint storage textures (TEXTURE_ADAPTER_SPECIFIC_FORMAT_FEATURES and the
    /// format's STORAGE_READ_ONLY flag): how CPU adapters hold matmul weights.
    pub storage_texture: bool,
    /// Cooperative matrices of 16×16×16, f16 × f16 → f32, at subgroup scope (tensor cores),
    /// with f16 and a fixed subgroup size of 16, 32 or 64: only when asked for with
    /// [`KernelOverrides::mm_coop`] (wgpu marks the feature experimental), see matmul_coop.wgsl.
    pub coop: bool,
}

/// Kernel choices forced for comparisons, fixed when the device opens (a second device opened
/// with other choices runs the other side of an A/B in one process). `moto bench --force NAME`
/// sets them by the names of [`KernelOverrides::NAMES`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct KernelOverrides {
    /// One column group per lane in the f32 subgroup matmul.
    pub mm_no_sg2: bool,
    /// f16 weights read 4 per load (no 8- or 16-column kernels).
    pub mm_no_h8: bool,
    /// f16 weights at 8 columns per lane instead of 16.
    pub mm_no_h16: bool,
    /// No texture copies of f16 weights (CPU adapters read them from buffers).
    pub mm_no_tex: bool,
    /// 64-invocation workgroups for the subgroup matmuls on CPU adapters too.
    pub mm_wg64: bool,
    /// GPUs run the subgroup / portable matmuls instead of the tiled one.
    pub mm_no_tiled: bool,
    /// f32 texture weights at two column groups per lane at most.
    pub mm_no_sg4: bool,
    /// The subgroup matmuls with texture weights load X from its buffer instead of a scratch
    /// texture copy (see scratch.rs).
    pub mm_no_xtex: bool,
    /// Those kernels read the residual from its buffer instead of a scratch texture copy.
    pub mm_no_rtex: bool,
    /// X is copied into that texture by a kernel (pack_x.wgsl) even where the queue could.
    pub mm_pack_x: bool,
    /// No matmul runs the rows past its last whole row tile apart.
    pub mm_no_tail: bool,
    /// GPUs run matmuls of 1–16 rows in the tiled kernel too.
    pub mm_no_splitk: bool,
    /// Rows per invocation (1, 2 or 4: 16-, 32- or 64-row tiles) of GPUs' tiled matmul above
    /// 16 rows, whatever the row count (an A/B of occupancy against tile reuse).
    pub mm_tiled_rows: Option<u32>,
    /// Open the device with cooperative matrices where the adapter has 16×16×16 f16 → f32
    /// ones, and run matmuls of more than 16 rows on them (X rounded to f16).
    pub mm_coop: bool,
    /// Queries per lane (1, 2 or 4) of the subgroup attention.
    pub attn_qpl: Option<u32>,
    /// Keys per tile (1, 2, 4 or 8) of the subgroup attention.
    pub attn_kt: Option<u32>,
    /// The subgroup attention reads K and V from their buffers on CPU adapters too, instead
    /// of a scratch texture copy.
    pub attn_no_tex: bool,
    /// The register-row norm reads its rows from their buffer on CPU adapters too, instead
    /// of a scratch texture copy.
    pub norm_no_tex: bool,
    /// A new bind group for every dispatch (the A/B of the bind-group cache, see bind.rs).
    pub no_bind_cache: bool,
    /// Choose kernels as for that kind of adapter (tile sizes, textures, workgroup shapes),
    /// whatever the adapter is. Tests run a GPU's choices on lavapipe this way, so the paths a
    /// real GPU takes are checked against the fixtures.
    pub kernels_for: Option<wgpu::DeviceType>,
}

/// The device type named by `cpu` or `gpu` (a discrete GPU), for [`KernelOverrides::kernels_for`].
pub fn parse_kernels_for(s: &str) -> Option<wgpu::DeviceType> {
    match s.trim().to_ascii_lowercase().as_str() {
        "cpu" => Some(wgpu::DeviceType::Cpu),
        "gpu" | "discrete" => Some(wgpu::DeviceType::DiscreteGpu),
        _ => None,
    }
}

impl KernelOverrides {
    /// The names [`KernelOverrides::set`] takes, with what each forces.
    pub const NAMES: &'static [(&'static str, &'static str)] = &[
        (
            "mm-no-sg2",
            "one column group per lane in the f32 subgroup matmul",
        ),
        ("mm-no-h8", "f16 weights read 4 per load"),
        ("mm-no-h16", "f16 weights at 8 columns per lane, not 16"),
        ("mm-no-tex", "no texture copies of weights"),
        (
            "mm-wg64",
            "64-invocation subgroup matmul workgroups on CPU adapters",
        ),
        ("mm-no-tiled", "no tiled matmul on GPUs"),
        (
            "mm-no-sg4",
            "f32 texture weights at two column groups per lane at most",
        ),
        (
            "mm-no-xtex",
            "X read from its buffer, not a scratch texture",
        ),
        (
            "mm-no-rtex",
            "the residual read from its buffer, not a scratch texture",
        ),
        (
            "mm-pack-x",
            "X packed into its texture by a kernel, not a queue copy",
        ),
        ("mm-no-tail", "no tail rows run apart"),
        ("mm-no-splitk", "no split-K matmul at 1-16 rows on GPUs"),
        (
            "mm-tiled-rows=1|2|4",
            "rows per invocation of the tiled matmul",
        ),
        (
            "mm-coop",
            "cooperative-matrix (tensor-core) matmul where offered",
        ),
        (
            "attn-qpl=1|2|4",
            "queries per lane of the subgroup attention",
        ),
        ("attn-kt=1|2|4|8", "keys per tile of the subgroup attention"),
        ("attn-no-tex", "attention K and V read from their buffers"),
        ("norm-no-tex", "norm rows read from their buffer"),
        ("no-bind-cache", "a new bind group for every dispatch"),
        (
            "kernels-for=cpu|gpu",
            "kernels chosen as for that kind of adapter",
        ),
    ];

    /// Sets the choice `spec` names (`mm-no-tiled`, `mm-tiled-rows=2`, ...; see [`Self::NAMES`]).
    pub fn set(&mut self, spec: &str) -> Result<()> {
        let (name, value) = match spec.split_once('=') {
            Some((n, v)) => (n.trim(), Some(v.trim())),
            None => (spec.trim(), None),
        };
        let bad = || {
            let names: Vec<&str> = Self::NAMES.iter().map(|(n, _)| *n).collect();
            Error::input(format!(
                "unknown kernel choice `{spec}`; one of: {}",
                names.join(", ")
            ))
        };
        let number = |allowed: &[u32]| -> Result<Option<u32>> {
            value
                .and_then(|v| v.parse().ok())
                .filter(|n| allowed.contains(n))
                .map(Some)
                .ok_or_else(bad)
        };
        let flag = match name {
            "mm-no-sg2" => &mut self.mm_no_sg2,
            "mm-no-h8" => &mut self.mm_no_h8,
            "mm-no-h16" => &mut self.mm_no_h16,
            "mm-no-tex" => &mut self.mm_no_tex,
            "mm-wg64" => &mut self.mm_wg64,
            "mm-no-tiled" => &mut self.mm_no_tiled,
            "mm-no-sg4" => &mut self.mm_no_sg4,
            "mm-no-xtex" => &mut self.mm_no_xtex,
            "mm-no-rtex" => &mut self.mm_no_rtex,
            "mm-pack-x" => &mut self.mm_pack_x,
            "mm-no-tail" => &mut self.mm_no_tail,
            "mm-no-splitk" => &mut self.mm_no_splitk,
            "mm-coop" => &mut self.mm_coop,
            "attn-no-tex" => &mut self.attn_no_tex,
            "norm-no-tex" => &mut self.norm_no_tex,
            "no-bind-cache" => &mut self.no_bind_cache,
            "mm-tiled-rows" => {
                self.mm_tiled_rows = number(&[1, 2, 4])?;
                return Ok(());
            }
            "attn-qpl" => {
                self.attn_qpl = number(&[1, 2, 4])?;
                return Ok(());
            }
            "attn-kt" => {
                self.attn_kt = number(&[1, 2, 4, 8])?;
                return Ok(());
            }
            "kernels-for" => {
                self.kernels_for = Some(value.and_then(parse_kernels_for).ok_or_else(bad)?);
                return Ok(());
            }
            _ => return Err(bad()),
        };
        if value.is_some() {
            return Err(bad());
        }
        *flag = true;
        Ok(())
    }
}

/// An open GPU device plus everything cached on it. Cheap to share behind an `Arc`.
pub struct Gpu {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    pub limits: wgpu::Limits,
    pub caps: Caps,
    /// Cooperative-matrix configurations the adapter reports (`moto info` lists them).
    pub coop_offered: Vec<wgpu::CooperativeMatrixProperties>,
    /// Why the kernels run without subgroups though the driver offers them at a fixed size:
    /// a dispatch saw another size than it reports (see subgroup_probe.rs).
    pub subgroup_refused: Option<String>,
    pub overrides: KernelOverrides,
    /// Matmul weights stay f32 whatever a folder stores ([`GpuOptions::f32_weights`]).
    pub f32_weights: bool,
    /// See [`GpuOptions::pipeline_threads`] and [`GpuOptions::log_pipelines`].
    pub(crate) pipeline_threads: usize,
    pub(crate) log_pipelines: bool,
    /// On CPU adapters, the driver's compute threads pinned one per CPU (see lavapipe/threads.rs).
    pub pinned: lavapipe::threads::Pinned,
    pub(crate) pipelines: PipelineCache,
    pub(crate) pool: Arc<BufferPool>,
    /// Per-call input and readback buffers kept across calls, and the graphs being recorded
    /// (see inputs.rs).
    pub(crate) inputs: Arc<inputs::InputPool>,
    /// Bind groups kept across submissions and the parameter arena (see bind.rs).
    pub(crate) binds: Arc<bind::BindCache>,
    /// Mapped memory the writes of the next submission are staged in (see staging.rs).
    pub(crate) staging: Mutex<staging::Staging>,
    /// Textures matmuls copy X into on CPU adapters (see scratch.rs).
    pub(crate) scratch: scratch::ScratchTextures,
    /// Dummy buffer bound where a kernel's optional input is absent.
    pub(crate) dummy: wgpu::Buffer,
    error: Arc<Mutex<Option<String>>>,
    lost: Arc<Mutex<Option<String>>>,
    /// Test mode: every activation is a fresh buffer filled with NaN, so elements a kernel
    /// fails to write show up as NaN instead of stale values from the pool.
    pub(crate) poison: std::sync::atomic::AtomicBool,
    /// Bytes of tensors uploaded with buffers of their own (weights, tables) or as textures,
    /// while they live.
    pub(crate) held: Arc<std::sync::atomic::AtomicU64>,
    /// Bytes of such uploads since the last submission, the bytes after which they are
    /// submitted, and how often that happened (see `Gpu::count_upload`).
    pub(crate) unflushed: std::sync::atomic::AtomicU64,
    pub(crate) upload_flush: std::sync::atomic::AtomicU64,
    pub(crate) upload_flushes: std::sync::atomic::AtomicU64,
    /// Graph submissions so far (tests check that a forward is one submission).
    pub(crate) submissions: std::sync::atomic::AtomicU64,
    /// Dispatches submitted so far (benchmarks report dispatches per forward).
    pub(crate) dispatched: std::sync::atomic::AtomicU64,
    /// Host nanoseconds of unprofiled graphs from their creation to the return of their
    /// submit: recording, bind groups, encoding. The GPU has nothing to do meanwhile, so on a
    /// fast GPU this is what a forward costs beyond its kernels (benchmarks report it).
    pub(crate) host_ns: std::sync::atomic::AtomicU64,
    /// While `Some`, every graph submission is profiled and its kernel times collected here
    /// (benchmarks use it for forwards that submit from inside a pipeline).
    pub(crate) profile: Mutex<Option<Vec<graph::KernelTime>>>,
}

/// See [`Gpu::bind_groups`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct BindGroupStats {
    pub created: u64,
    pub reused: u64,
    pub cached: usize,
    /// Whether groups are kept for reuse at all (`no_bind_cache` turns it off).
    pub caching: bool,
}

/// The cooperative-matrix configuration matmul_coop.wgsl is written for.
pub fn coop_16_f16_f32(p: &wgpu::CooperativeMatrixProperties) -> bool {
    use wgpu::CooperativeScalarType as T;
    (p.m_size, p.n_size, p.k_size) == (16, 16, 16) && p.ab_type == T::F16 && p.cr_type == T::F32
}

impl Gpu {
    /// Opens the adapter chosen by `opts` (or the best one present).
    pub fn new(opts: &GpuOptions) -> Result<Arc<Gpu>> {
        // One device opening at a time: it tells its driver's threads by the ones new since
        // its snapshot (see lavapipe/threads.rs).
        let _opening = lavapipe::threads::opening();
        pollster::block_on(Self::new_async(opts))
    }

    async fn new_async(opts: &GpuOptions) -> Result<Arc<Gpu>> {
        // Threads before the driver starts its own (see lavapipe/threads.rs).
        let threads_before = lavapipe::threads::snapshot();
        let spec = AdapterSpec::parse(opts.adapter.as_deref().unwrap_or(""))?;
        let adapter = adapter::pick(&spec).await?;
        let info = adapter.get_info();
        let offered = adapter.features();
        let mut features = wgpu::Features::empty();
        let f16 = offered.contains(wgpu::Features::SHADER_F16) && !opts.no_f16;
        if f16 {
            features |= wgpu::Features::SHADER_F16;
        }
        let sg_on = offered.contains(wgpu::Features::SUBGROUP) && !opts.no_subgroup;
        if sg_on {
            features |= wgpu::Features::SUBGROUP;
        }
        let ts = offered.contains(wgpu::Features::TIMESTAMP_QUERY) && !opts.no_timestamp;
        if ts {
            features |= wgpu::Features::TIMESTAMP_QUERY;
        }
        let storage_texture = offered
            .contains(wgpu::Features::TEXTURE_ADAPTER_SPECIFIC_FORMAT_FEATURES)
            && adapter
                .get_texture_format_features(wgpu::TextureFormat::Rgba32Uint)
                .flags
                .contains(wgpu::TextureFormatFeatureFlags::STORAGE_READ_ONLY);
        if storage_texture {
            features |= wgpu::Features::TEXTURE_ADAPTER_SPECIFIC_FORMAT_FEATURES;
        }
        let overrides = opts.kernels;
        // Ask for everything the adapter offers: MAE-L and GPT tensors need more than the
        // WebGPU defaults (256 MiB buffers, 128 MiB bindings, 256 invocations).
        let limits = adapter.limits();
        let fixed_sg =
            (info.subgroup_min_size == info.subgroup_max_size).then_some(info.subgroup_min_size);
        let coop_offered = if offered.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX) {
            adapter.cooperative_matrix_properties()
        } else {
            Vec::new()
        };
        let coop = overrides.mm_coop
            && f16
            && sg_on
            && offered.contains(wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX)
            && coop_offered.iter().any(coop_16_f16_f32)
            && fixed_sg.is_some_and(|sg| {
                [16, 32, 64].contains(&sg)
                    && 4 * sg
                        <= limits
                            .max_compute_invocations_per_workgroup
                            .min(limits.max_compute_workgroup_size_x)
            });
        let experimental = if coop {
            features |= wgpu::Features::EXPERIMENTAL_COOPERATIVE_MATRIX;
            // SAFETY: wgpu's token for experimental features; only asked for with `mm_coop`,
            // and only matmul_coop.wgsl uses the feature.
            unsafe { wgpu::ExperimentalFeatures::enabled() }
        } else {
            wgpu::ExperimentalFeatures::disabled()
        };
        let (device, queue) = adapter
            .request_device(&wgpu::DeviceDescriptor {
                label: Some("moto"),
                required_features: features,
                required_limits: limits.clone(),
                experimental_features: experimental,
                memory_hints: wgpu::MemoryHints::Performance,
                trace: wgpu::Trace::Off,
            })
            .await
            .map_err(|e| Error::Device(e.to_string()))?;
        let mut subgroup = (sg_on
            && info.subgroup_min_size == info.subgroup_max_size
            && info.subgroup_min_size >= 4
            && info.subgroup_min_size <= 64)
            .then_some(info.subgroup_min_size);
        let mut coop = coop;
        let mut subgroup_refused = None;
        if let Some(size) = subgroup {
            if let Err(why) = subgroup_probe::check(&device, &queue, size).await {
                (subgroup, coop, subgroup_refused) = (None, false, Some(why));
            }
        }
        let error = Arc::new(Mutex::new(None));
        let lost = Arc::new(Mutex::new(None));
        {
            let error = error.clone();
            device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
                let mut slot = error.lock().unwrap_or_else(|p| p.into_inner());
                if slot.is_none() {
                    *slot = Some(e.to_string());
                }
            }));
            let lost = lost.clone();
            // Destroyed too: a device destroyed under a loaded model must fail its next call
            // as lost (at the Gpu's own drop nothing reads this any more).
            device.set_device_lost_callback(move |reason, msg| {
                let why = if msg.is_empty() {
                    format!("{reason:?}")
                } else {
                    format!("{reason:?}: {msg}")
                };
                *lost.lock().unwrap_or_else(|p| p.into_inner()) = Some(why);
            });
        }
        let pinned = if opts.no_pin {
            lavapipe::threads::Pinned {
                skipped: Some("asked for with no_pin"),
                ..Default::default()
            }
        } else if info.device_type == wgpu::DeviceType::Cpu {
            lavapipe::threads::pin_new_workers(&threads_before)
        } else {
            lavapipe::threads::Pinned {
                skipped: Some("not a CPU adapter"),
                ..Default::default()
            }
        };
        let dummy = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("dummy"),
            size: 256,
            usage: wgpu::BufferUsages::STORAGE,
            mapped_at_creation: false,
        });
        Ok(Arc::new(Gpu {
            device,
            queue,
            info,
            limits,
            caps: Caps {
                f16,
                subgroup,
                timestamp: ts,
                storage_texture,
                coop,
            },
            coop_offered,
            subgroup_refused,
            overrides,
            f32_weights: opts.f32_weights,
            pipeline_threads: opts
                .pipeline_threads
                .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
                .max(1),
            log_pipelines: opts.log_pipelines,
            pinned,
            pipelines: PipelineCache::default(),
            pool: Arc::new(BufferPool::default()),
            inputs: Default::default(),
            binds: Arc::new(bind::BindCache::new(overrides.no_bind_cache)),
            staging: Default::default(),
            scratch: Default::default(),
            dummy,
            error,
            lost,
            poison: Default::default(),
            held: Default::default(),
            unflushed: Default::default(),
            upload_flush: (256u64 << 20).into(),
            upload_flushes: Default::default(),
            submissions: Default::default(),
            dispatched: Default::default(),
            host_ns: Default::default(),
            profile: Mutex::new(None),
        }))
    }

    /// The kind of adapter kernels are chosen for: the adapter's own type unless
    /// `kernels_for` overrides it.
    pub fn kernel_device(&self) -> wgpu::DeviceType {
        self.overrides.kernels_for.unwrap_or(self.info.device_type)
    }

    /// One line naming the adapter, for logs and benchmark tables (and the kind of adapter
    /// kernels are chosen for, where `kernels_for` differs from it, and the tensor-core matmul
    /// where it is on).
    pub fn adapter_name(&self) -> String {
        let i = &self.info;
        // Benchmark rows name what changes their numbers beyond the adapter itself.
        let coop = if self.caps.coop {
            ", cooperative-matrix matmul"
        } else {
            ""
        };
        match self.kernel_device() {
            d if d != i.device_type => format!(
                "{} ({:?}, {:?}, kernels for {d:?}{coop})",
                i.name, i.backend, i.device_type
            ),
            _ => format!("{} ({:?}, {:?}{coop})", i.name, i.backend, i.device_type),
        }
    }

    /// Largest storage binding the device allows, in bytes.
    pub fn max_binding(&self) -> u64 {
        self.limits
            .max_storage_buffer_binding_size
            .min(self.limits.max_buffer_size)
    }

    /// Returns the first error the device reported since the last check (validation, out of
    /// memory, device lost), so callers turn it into a `Result` instead of a panic.
    pub fn check(&self) -> Result<()> {
        self.check_lost()?;
        if let Some(msg) = self.error.lock().unwrap_or_else(|p| p.into_inner()).take() {
            return Err(Error::Gpu(msg));
        }
        Ok(())
    }

    /// Fails once the device is lost (or destroyed): what a call reports before it writes
    /// inputs, whose buffers a lost device no longer makes.
    pub fn check_lost(&self) -> Result<()> {
        match self.lost.lock().unwrap_or_else(|p| p.into_inner()).clone() {
            Some(msg) => Err(Error::DeviceLost(msg)),
            None => Ok(()),
        }
    }

    /// Weight bytes uploaded between two submissions at most (256 MiB by default; the queue
    /// copies them in while the rest loads). Tests set it small.
    pub fn set_upload_flush(&self, bytes: u64) {
        self.upload_flush
            .store(bytes.max(1), std::sync::atomic::Ordering::Relaxed);
    }

    /// How often uploads were submitted while a model loaded (see [`Gpu::set_upload_flush`]).
    pub fn upload_flushes(&self) -> u64 {
        self.upload_flushes
            .load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Turns NaN-poisoned fresh activations on or off (for tests).
    pub fn set_poison(&self, on: bool) {
        self.poison.store(on, std::sync::atomic::Ordering::Relaxed);
    }

    /// Starts recording a forward pass.
    pub fn graph(self: &Arc<Self>) -> Graph {
        Graph::new(self.clone())
    }

    /// Bytes currently held by the activation pool (free and in use; the pool only grows, so
    /// this is also its peak), by per-call input buffers and by scratch textures.
    pub fn pool_bytes(&self) -> u64 {
        self.pool.total_bytes()
            + self
                .inputs
                .input_bytes
                .load(std::sync::atomic::Ordering::Relaxed)
            + self.scratch.bytes()
    }

    /// Graph submissions so far.
    pub fn submissions(&self) -> u64 {
        self.submissions.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Dispatches submitted so far.
    pub fn dispatched(&self) -> u64 {
        self.dispatched.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Bind groups created and reused so far, and cached now (a forward run again should
    /// reuse nearly all of its own).
    pub fn bind_groups(&self) -> BindGroupStats {
        let b = self.binds.lock();
        BindGroupStats {
            created: b.created,
            reused: b.reused,
            cached: b.cached(),
            caching: !b.off,
        }
    }

    /// Chunks of staging memory made so far for inputs and kernel parameters (staging.rs);
    /// steady calls reuse theirs.
    pub fn staging_chunks(&self) -> u64 {
        self.staging.lock().unwrap_or_else(|p| p.into_inner()).made
    }

    /// Host milliseconds spent so far recording, encoding and submitting unprofiled graphs.
    pub fn host_ms(&self) -> f64 {
        self.host_ns.load(std::sync::atomic::Ordering::Relaxed) as f64 / 1e6
    }

    /// Whether [`Gpu::profiled`] is collecting kernel times right now.
    pub fn is_profiling(&self) -> bool {
        self.profile
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .is_some()
    }

    /// Runs `f` with every graph submission profiled (timestamp queries, one pass per dispatch)
    /// and returns its result with the kernel times of all its submissions. The switch is per
    /// device: submissions from other threads meanwhile are profiled (and counted) too.
    pub fn profiled<R>(&self, f: impl FnOnce() -> Result<R>) -> Result<(R, Vec<KernelTime>)> {
        *self.profile.lock().unwrap_or_else(|p| p.into_inner()) = Some(Vec::new());
        let r = f();
        let times = self
            .profile
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take()
            .unwrap_or_default();
        Ok((r?, times))
    }

    /// Bytes uploaded into buffers of their own (weights and tables) or textures that are
    /// still held: a dropped model's weights no longer count.
    pub fn held_bytes(&self) -> u64 {
        self.held.load(std::sync::atomic::Ordering::Relaxed)
    }
}

#[cfg(test)]
mod tests {
    use super::KernelOverrides;

    #[test]
    fn every_listed_kernel_choice_parses_and_changes_something() {
        for (name, _) in KernelOverrides::NAMES {
            let spec = match name.split_once('=') {
                Some((n, values)) => format!("{n}={}", values.split('|').next().unwrap()),
                None => name.to_string(),
            };
            let mut k = KernelOverrides::default();
            k.set(&spec).unwrap_or_else(|e| panic!("{spec}: {e}"));
            assert_ne!(k, KernelOverrides::default(), "{spec} set nothing");
        }
        let mut k = KernelOverrides::default();
        k.set("mm-tiled-rows=2").unwrap();
        assert_eq!(k.mm_tiled_rows, Some(2));
        for bad in [
            "mm-tiled-rows=3",
            "mm-no-tiled=1",
            "attn-kt",
            "nothing",
            "kernels-for=tpu",
        ] {
            let e = KernelOverrides::default().set(bad).unwrap_err().to_string();
            assert!(e.contains("mm-no-tiled"), "{bad}: {e}");
        }
    }
}
