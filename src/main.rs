//! `moto` command line.

mod cli;

use clap::{Parser, Subcommand};
use moto::gpu::{describe_adapter, Gpu, GpuOptions};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "moto",
    version,
    about = "Moto robot-learning models on any GPU (wgpu + WGSL)"
)]
struct Cli {
    /// Adapter to use: backend (vulkan, metal, dx12, gl), type (discrete, integrated, cpu) and/or a
    /// name substring, joined by ':' (e.g. `vulkan:llvmpipe`). Default: the best one present.
    #[arg(long, global = true, env = "MOTO_ADAPTER")]
    adapter: Option<String>,
    /// Leave SHADER_F16 off: f32 weights and kernels only.
    #[arg(long, global = true, env = "MOTO_NO_F16")]
    no_f16: bool,
    /// Leave SUBGROUP off: the portable kernels only.
    #[arg(long, global = true, env = "MOTO_NO_SUBGROUP")]
    no_subgroup: bool,
    /// Keep matmul weights in f32 even where a model folder stores f16.
    #[arg(long, global = true)]
    f32_weights: bool,
    /// Choose kernels as for that kind of adapter, whatever the adapter is: `gpu` runs a
    /// GPU's kernel choices on lavapipe (for tests), `cpu` a CPU adapter's.
    #[arg(long, global = true, env = "MOTO_KERNELS_FOR", value_parser = ["cpu", "gpu"])]
    kernels_for: Option<String>,
    /// CPU adapters: leave lavapipe's compute threads to the scheduler instead of pinning them.
    #[arg(long, global = true)]
    no_pin: bool,
    /// Print how long building the kernels' pipelines took.
    #[arg(long, global = true)]
    log_pipelines: bool,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run every stage on a real sample clip with the shipped demo models.
    Demo {
        /// Output folder for the strips, GIF and summary.json.
        #[arg(long, default_value = "moto-demo")]
        out: PathBuf,
        /// Folder with converted `latent_motion_tokenizer/`, `moto_gpt_pretrained/` (and
        /// optionally `moto_gpt_finetuned/`) instead of the shipped demo models.
        #[arg(long)]
        model_dir: Option<PathBuf>,
        /// Sample clip (see weights/samples/instructions.json).
        #[arg(long)]
        clip: Option<String>,
        /// Frames of the clip to use (at least 3, so that the shuffled order the score compares
        /// against differs from the real one).
        #[arg(long, default_value_t = 9)]
        frames: usize,
    },
    /// Print the adapter in use, every adapter present, limits and optional features.
    Info,
    /// Write every WGSL kernel source the engine generates, one file each, with a manifest
    /// (for validating them with a WebGPU compiler: tools/tint).
    Kernels {
        /// Output folder.
        #[arg(long)]
        dump: PathBuf,
        /// Only the matmul kernels the plans choose on a GPU (32- and 64-lane subgroups) or on
        /// lavapipe (8 and 16 lanes); default both.
        #[arg(long = "for", value_parser = ["gpu", "cpu"])]
        target: Option<String>,
    },
    /// Convert an official Moto checkpoint (+ the HF MAE and T5 folders) into a moto folder.
    Convert {
        /// Official checkpoint folder (config.yaml + pytorch_model.bin).
        #[arg(long)]
        official: PathBuf,
        /// HF `facebook/vit-mae-large` folder.
        #[arg(long)]
        mae: PathBuf,
        /// HF `t5-base` folder (Moto-GPT models).
        #[arg(long)]
        t5: Option<PathBuf>,
        /// Output folder (written atomically).
        #[arg(long)]
        out: PathBuf,
        /// Storage dtype of the weights.
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DTypeArg,
        /// Replace an existing output folder.
        #[arg(long)]
        force: bool,
    },
    /// Kind, sizes, parameters per component, dtype and bytes of a converted or official folder.
    Inspect {
        dir: PathBuf,
        /// Also verify each file of a converted folder against the checksum its config.json
        /// records (exit 1 on a mismatch).
        #[arg(long)]
        verify: bool,
    },
    /// Motion token ids of consecutive frame pairs (images, a folder of frames, or a video).
    Tokenize {
        #[arg(long)]
        model: PathBuf,
        /// Use every N-th frame.
        #[arg(long, default_value_t = 1)]
        stride: usize,
        #[arg(long)]
        json: bool,
        /// Write the intermediate tensors (pixels, mae.last_hidden_state, m_former.*, vq_down,
        /// vq.distances, ids) to this safetensors file.
        #[arg(long)]
        dump: Option<PathBuf>,
        #[arg(long)]
        quiet: bool,
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
    },
    /// The next frame predicted from a frame and motion token ids.
    Decode {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        frame: PathBuf,
        /// Comma-separated ids, e.g. 3,17,0,5,99,12,7,64.
        #[arg(long, allow_hyphen_values = true)]
        ids: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        dump: Option<PathBuf>,
    },
    /// Video imitation: a demo's motion applied to a new first frame, as an animated GIF.
    Imitate {
        #[arg(long)]
        model: PathBuf,
        #[arg(long, num_args = 1.., required = true)]
        demo: Vec<PathBuf>,
        #[arg(long)]
        frame: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Also write every frame as PNG here.
        #[arg(long)]
        frames_dir: Option<PathBuf>,
        #[arg(long, default_value_t = 1)]
        stride: usize,
        #[arg(long)]
        dump: Option<PathBuf>,
        #[arg(long)]
        quiet: bool,
    },
    /// Generate a latent-motion trajectory and its frames from a frame and an instruction.
    Generate {
        #[arg(long)]
        gpt: PathBuf,
        #[arg(long)]
        tokenizer: PathBuf,
        #[arg(long)]
        frame: PathBuf,
        #[arg(long)]
        instruction: String,
        /// Frames to generate.
        #[arg(long, default_value_t = 8)]
        frames: usize,
        /// Deterministic beam search with K beams (default: greedy).
        #[arg(long, conflicts_with = "sample")]
        beam: Option<usize>,
        /// Multinomial sampling (with --temperature, --top-k, --top-p, --seed).
        #[arg(long)]
        sample: bool,
        #[arg(long, default_value_t = 1.0)]
        temperature: f32,
        #[arg(long, default_value_t = 0)]
        top_k: usize,
        #[arg(long, default_value_t = 1.0)]
        top_p: f32,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Re-run the whole GPT for every token, as the official code does.
        #[arg(long)]
        no_kv_cache: bool,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        json: bool,
        #[arg(long)]
        dump: Option<PathBuf>,
        #[arg(long)]
        quiet: bool,
    },
    /// Teacher-forced log-likelihood of the motion in a frame sequence.
    Score {
        #[arg(long)]
        gpt: PathBuf,
        #[arg(long)]
        tokenizer: PathBuf,
        #[arg(long)]
        instruction: String,
        #[arg(long)]
        json: bool,
        #[arg(required = true)]
        inputs: Vec<PathBuf>,
    },
    /// One policy step of a fine-tuned Moto-GPT: a chunk of actions (arm deltas + gripper; 7-D for the released models),
    /// or with --episode the evaluation loop over an episode's frames, one action per frame.
    Act {
        #[arg(long)]
        model: PathBuf,
        /// The observation of one policy step (timed: first call and steady state).
        #[arg(long, required_unless_present = "episode")]
        frame: Option<PathBuf>,
        /// An episode's observations in order (image files, a folder of frames, or a video), run
        /// as the official evaluation loop runs them: a call returns a chunk of actions, which
        /// the frames after it take one each until the chunk is used up and the next frame
        /// calls again (every frame calls with --temporal-ensemble).
        #[arg(long, num_args = 1.., conflicts_with_all = ["frame", "dump"])]
        episode: Vec<PathBuf>,
        #[arg(long)]
        instruction: String,
        #[command(flatten)]
        policy: PolicyArgs,
        #[arg(long)]
        json: bool,
        /// Write the step's intermediate tensors (T5 output, GPT inputs and mask, hidden states,
        /// logits, actions) to this safetensors file.
        #[arg(long)]
        dump: Option<PathBuf>,
    },
    /// Serve a fine-tuned policy over the openpi websocket + msgpack protocol.
    Serve {
        #[arg(long)]
        model: PathBuf,
        /// Folder whose tokenizer.json (the T5 text tokenizer) replaces the model folder's.
        #[arg(long, alias = "tokenizer")]
        text_tokenizer: Option<PathBuf>,
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Require `Authorization: Api-Key KEY` from clients.
        #[arg(long, env = "MOTO_API_KEY")]
        api_key: Option<String>,
        /// Largest request message, in bytes.
        #[arg(long, default_value_t = 32 << 20)]
        max_message_bytes: usize,
        /// Largest image side a request may send, in pixels.
        #[arg(long, default_value_t = 4096)]
        max_image_side: usize,
        /// Seconds from a connection's start to the end of its websocket handshake.
        #[arg(long, default_value_t = 10.0)]
        handshake_timeout: f64,
        /// Seconds from a message's first byte to its last (waiting for the GPU does not count).
        #[arg(long, default_value_t = 30.0)]
        message_timeout: f64,
        /// Clients served at once; one more is answered 503.
        #[arg(long, default_value_t = 64)]
        max_connections: usize,
        #[command(flatten)]
        policy: PolicyArgs,
        /// An instruction the clients will send (repeatable): the warm-up before serving
        /// builds the kernels of its length too and caches its T5 features, so its first
        /// request runs at full speed.
        #[arg(long = "warm-up", value_name = "INSTRUCTION")]
        warm_up: Vec<String>,
    },
    /// Benchmarks at the released sizes with random weights (all tables when no subcommand).
    Bench {
        #[command(subcommand)]
        what: Option<BenchWhat>,
        /// One JSON object per line.
        #[arg(long)]
        json: bool,
        /// Weight storage of the model stages (the kernel table times both): f16 halves the
        /// weights' memory where the adapter has SHADER_F16.
        #[arg(long, value_enum, default_value = "f32", global = true)]
        dtype: DTypeArg,
        /// Force a kernel choice for an A/B run (repeatable): mm-no-tiled, mm-no-splitk,
        /// mm-tiled-rows=1|2|4, mm-coop, no-bind-cache, ... (`moto bench --force help` lists
        /// them all).
        #[arg(long, global = true, value_name = "CHOICE")]
        force: Vec<String>,
        /// Print each stage's per-kernel GPU-time table under its row (adapters with
        /// timestamp queries).
        #[arg(long, global = true)]
        profile: bool,
    },
}

/// The policy options `act` and `serve` share.
#[derive(clap::Args)]
struct PolicyArgs {
    /// Actions a call predicts and keeps (test_chunk_size: 5 for RT-1 / SIMPLER, 8 for CALVIN);
    /// default sequence_length x chunk_size of the model (10 for the shipped action model). A
    /// reply holds this many rows, or one with --temporal-ensemble; the server's metadata
    /// `chunk_size` is that number of rows (openpi's ActionChunkBroker action_horizon).
    #[arg(long)]
    chunk: Option<usize>,
    /// Mask-latent-motion probability: 1 = one pass (official), 0 = decode latents first.
    #[arg(long, default_value_t = 1)]
    mlmp: u8,
    /// Gripper mapped to ±1 by sign (CALVIN).
    #[arg(long)]
    binary_gripper: bool,
    /// With --mlmp 0: decode the latents by full recomputation (the official flow) instead of
    /// the KV cache.
    #[arg(long)]
    no_kv_cache: bool,
    /// The official uniform temporal ensemble: each call returns one action, the mean of what
    /// every chunk so far predicted for the current step (reset with the episode).
    #[arg(long)]
    temporal_ensemble: bool,
}

impl PolicyArgs {
    fn options(&self) -> moto::pipelines::policy::PolicyOptions {
        moto::pipelines::policy::PolicyOptions {
            chunk: self.chunk,
            mlmp: self.mlmp,
            binary_gripper: self.binary_gripper,
            temporal_ensemble: self.temporal_ensemble,
            kv_cache: !self.no_kv_cache,
        }
    }
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum DTypeArg {
    F32,
    F16,
}

#[derive(Subcommand)]
enum BenchWhat {
    /// The tokenizer stages at the released sizes (random weights).
    Tokenizer {
        #[arg(long)]
        json: bool,
    },
    /// T5, MAE, a GPT pass, a policy step and greedy latent decoding with / without the KV cache.
    Gpt {
        #[arg(long)]
        json: bool,
    },
    /// Same as `gpt`.
    Policy {
        #[arg(long)]
        json: bool,
    },
    /// Matmul at the Moto shapes, LayerNorm, attention; ms, GFLOP/s and share of FMA peak.
    Kernels {
        /// One JSON object per line instead of a table.
        #[arg(long)]
        json: bool,
        /// Skip the 2048³ matmul.
        #[arg(long)]
        quick: bool,
    },
}

/// The device options of `cli`'s global flags (and, for `moto bench`, its `--force`d kernel
/// choices).
fn gpu_options(cli: &Cli) -> moto::Result<GpuOptions> {
    let mut kernels = moto::gpu::KernelOverrides::default();
    if let Some(k) = &cli.kernels_for {
        kernels.set(&format!("kernels-for={k}"))?;
    }
    if let Cmd::Bench { force, .. } = &cli.cmd {
        for f in force {
            kernels.set(f)?;
        }
    }
    Ok(GpuOptions {
        adapter: cli.adapter.clone(),
        no_f16: cli.no_f16,
        no_subgroup: cli.no_subgroup,
        f32_weights: cli.f32_weights,
        kernels,
        no_pin: cli.no_pin,
        log_pipelines: cli.log_pipelines,
        ..Default::default()
    })
}

fn open(cli: &Cli) -> moto::Result<std::sync::Arc<Gpu>> {
    let gpu = Gpu::new(&gpu_options(cli)?)?;
    eprintln!("adapter: {}", describe_adapter(&gpu.info));
    Ok(gpu)
}

fn info(cli: &Cli) -> moto::Result<()> {
    let all = pollster::block_on(moto::gpu::list_adapters());
    println!("adapters present:");
    for a in &all {
        println!("  {}", describe_adapter(&a.get_info()));
    }
    let gpu = open(cli)?;
    let i = &gpu.info;
    println!("in use: {}", i.name);
    println!("  backend      {:?}", i.backend);
    println!("  device type  {:?}", i.device_type);
    if gpu.kernel_device() != i.device_type {
        println!("  kernels for  {:?} (--kernels-for)", gpu.kernel_device());
    }
    println!("  driver       {} {}", i.driver, i.driver_info);
    println!(
        "  subgroups    {}..{} lanes",
        i.subgroup_min_size, i.subgroup_max_size
    );
    if let (wgpu::DeviceType::Cpu, Some(w)) = (i.device_type, VECTOR_WIDTH.get()) {
        println!("  vectors      {w}");
    }
    if i.device_type == wgpu::DeviceType::Cpu {
        println!("  threads      {}", gpu.pinned);
    }
    let l = &gpu.limits;
    println!("limits:");
    println!("  max_buffer_size                   {}", l.max_buffer_size);
    println!(
        "  max_storage_buffer_binding_size   {}",
        l.max_storage_buffer_binding_size
    );
    println!(
        "  max_storage_buffers_per_stage     {}",
        l.max_storage_buffers_per_shader_stage
    );
    println!(
        "  max_uniform_buffer_binding_size   {}",
        l.max_uniform_buffer_binding_size
    );
    println!(
        "  max_compute_workgroup_storage     {}",
        l.max_compute_workgroup_storage_size
    );
    println!(
        "  max_compute_invocations_per_wg    {}",
        l.max_compute_invocations_per_workgroup
    );
    println!(
        "  max_compute_workgroups_per_dim    {}",
        l.max_compute_workgroups_per_dimension
    );
    let c = &gpu.caps;
    println!("optional features in use (--no-f16 / --no-subgroup switch them off):");
    println!("  SHADER_F16       {}", if c.f16 { "yes" } else { "no" });
    println!(
        "  SUBGROUP         {}",
        match c.subgroup {
            Some(s) => format!("yes (fixed size {s}: subgroup matmul)"),
            None => match &gpu.subgroup_refused {
                Some(why) => format!("off: {why} (portable matmul)"),
                None => "no (portable matmul)".into(),
            },
        }
    );
    println!(
        "  TIMESTAMP_QUERY  {}",
        if c.timestamp { "yes" } else { "no" }
    );
    let wanted = gpu.coop_offered.iter().any(moto::gpu::coop_16_f16_f32);
    println!(
        "  COOP_MATRIX      {}",
        match (c.coop, gpu.coop_offered.is_empty(), wanted) {
            (true, _, _) => "yes (16x16x16 f16 -> f32: matmul_coop, X rounded to f16)",
            (false, true, _) => "no (the adapter offers no cooperative matrices)",
            (false, false, false) => "no (none of 16x16x16 f16 -> f32)",
            (false, false, true) => "offered, off (`moto bench --force mm-coop` runs it; needs SHADER_F16 and a fixed subgroup size of 16, 32 or 64)",
        }
    );
    for p in &gpu.coop_offered {
        println!(
            "    {}x{}x{} {:?} x {:?} -> {:?}{}",
            p.m_size,
            p.n_size,
            p.k_size,
            p.ab_type,
            p.ab_type,
            p.cr_type,
            if p.saturating_accumulation {
                " (saturating)"
            } else {
                ""
            }
        );
    }
    Ok(())
}

fn run(cli: &Cli) -> moto::Result<()> {
    match &cli.cmd {
        Cmd::Info => info(cli),
        Cmd::Kernels { dump, target } => cli::kernels::dump(dump, target.as_deref()),
        Cmd::Demo {
            out,
            model_dir,
            clip,
            frames,
        } => {
            let gpu = open(cli)?;
            cli::demo::demo(
                &gpu,
                &cli::demo::DemoArgs {
                    out,
                    model_dir: model_dir.as_deref(),
                    clip: clip.as_deref(),
                    frames: *frames,
                },
            )
        }
        Cmd::Convert {
            official,
            mae,
            t5,
            out,
            dtype,
            force,
        } => {
            use moto::checkpoint::convert::{convert, ConvertOptions, StoreDType};
            let dtype = match dtype {
                DTypeArg::F32 => StoreDType::F32,
                DTypeArg::F16 => StoreDType::F16,
            };
            let r = convert(&ConvertOptions {
                official: official.clone(),
                mae: mae.clone(),
                t5: t5.clone(),
                out: out.clone(),
                dtype,
                force: *force,
            })?;
            println!(
                "converted {} ({}): {} tensors, {} parameters -> {}",
                official.display(),
                r.kind,
                r.tensors,
                r.params,
                out.display()
            );
            if !r.dropped.is_empty() {
                println!(
                    "dropped {} causal-mask buffers (regenerated at run time)",
                    r.dropped.len()
                );
            }
            Ok(())
        }
        Cmd::Tokenize {
            model,
            stride,
            json,
            dump,
            quiet,
            inputs,
        } => {
            let gpu = open(cli)?;
            cli::tokenizer::tokenize(
                &gpu,
                &cli::tokenizer::TokenizeArgs {
                    model,
                    stride: *stride,
                    json: *json,
                    inputs,
                    dump: dump.as_deref(),
                    quiet: *quiet,
                },
            )
        }
        Cmd::Decode {
            model,
            frame,
            ids,
            out,
            dump,
        } => {
            let gpu = open(cli)?;
            cli::tokenizer::decode(&gpu, model, frame, ids, out, dump.as_deref())
        }
        Cmd::Imitate {
            model,
            demo,
            frame,
            out,
            frames_dir,
            stride,
            dump,
            quiet,
        } => {
            let gpu = open(cli)?;
            cli::tokenizer::imitate(
                &gpu,
                &cli::tokenizer::ImitateArgs {
                    model,
                    demo,
                    frame,
                    out,
                    frames_dir: frames_dir.as_deref(),
                    stride: *stride,
                    dump: dump.as_deref(),
                    quiet: *quiet,
                },
            )
        }
        Cmd::Generate {
            gpt,
            tokenizer,
            frame,
            instruction,
            frames,
            beam,
            sample,
            temperature,
            top_k,
            top_p,
            seed,
            no_kv_cache,
            out,
            json,
            dump,
            quiet,
        } => {
            use moto::pipelines::generate::Decoding;
            let decoding = if *sample {
                Decoding::Sample {
                    beams: beam.unwrap_or(1),
                    temperature: *temperature,
                    top_k: *top_k,
                    top_p: *top_p,
                    seed: *seed,
                }
            } else if let Some(k) = beam {
                Decoding::Beam(*k)
            } else {
                Decoding::Greedy
            };
            let gpu = open(cli)?;
            cli::gpt::generate(
                &gpu,
                &cli::gpt::GenerateArgs {
                    gpt,
                    tokenizer,
                    frame,
                    instruction,
                    frames: *frames,
                    decoding,
                    kv_cache: !no_kv_cache,
                    out,
                    json: *json,
                    dump: dump.as_deref(),
                    quiet: *quiet,
                },
            )
        }
        Cmd::Score {
            gpt,
            tokenizer,
            instruction,
            json,
            inputs,
        } => {
            let gpu = open(cli)?;
            cli::gpt::score(&gpu, gpt, tokenizer, instruction, inputs, *json)
        }
        Cmd::Act {
            model,
            frame,
            episode,
            instruction,
            policy,
            json,
            dump,
        } => {
            let gpu = open(cli)?;
            let obs = match frame {
                Some(f) => cli::gpt::Observations::Frame(f),
                None => cli::gpt::Observations::Episode(episode),
            };
            cli::gpt::act(
                &gpu,
                &cli::gpt::ActArgs {
                    model,
                    obs,
                    instruction,
                    opts: policy.options(),
                    json: *json,
                    dump: dump.as_deref(),
                },
            )
        }
        Cmd::Serve {
            model,
            text_tokenizer,
            host,
            port,
            api_key,
            max_message_bytes,
            max_image_side,
            handshake_timeout,
            message_timeout,
            max_connections,
            policy,
            warm_up,
        } => {
            let seconds = |s: f64, flag: &str| {
                if s.is_finite() && s > 0.0 && s <= 86400.0 {
                    Ok(std::time::Duration::from_secs_f64(s))
                } else {
                    Err(moto::Error::input(format!(
                        "{flag} must be more than 0 and at most 86400 seconds, got {s}"
                    )))
                }
            };
            let sopts = moto::server::ServerOptions {
                host: host.clone(),
                port: *port,
                api_key: api_key.clone(),
                max_message_bytes: *max_message_bytes,
                max_image_side: *max_image_side,
                handshake_timeout: seconds(*handshake_timeout, "--handshake-timeout")?,
                message_timeout: seconds(*message_timeout, "--message-timeout")?,
                max_connections: *max_connections,
            };
            // Every option is checked and the port bound before the model loads.
            let listener = moto::server::bind(&sopts)?;
            let gpu = open(cli)?;
            let gpt = match text_tokenizer {
                Some(t) => moto::models::moto_gpt::MotoGpt::load_with_tokenizer(&gpu, model, t)?,
                None => moto::models::moto_gpt::MotoGpt::load(&gpu, model)?,
            };
            let policy = moto::pipelines::policy::Policy::new(gpt, policy.options())?;
            let t = std::time::Instant::now();
            if warm_up.is_empty() {
                policy.warm_up()?;
            } else {
                policy.warm_up_for(&warm_up.iter().map(String::as_str).collect::<Vec<_>>())?;
            }
            eprintln!(
                "pipelines ready in {:.0} ms",
                t.elapsed().as_secs_f64() * 1e3
            );
            let running = moto::server::start_on(listener, policy, sopts)?;
            println!(
                "serving {} on ws://{} (GET /healthz for health)",
                model.display(),
                running.addr
            );
            let _ = running.thread.join();
            Ok(())
        }
        Cmd::Inspect { dir, verify } => {
            print!("{}", moto::checkpoint::inspect::inspect(dir)?);
            if *verify {
                print!("{}", moto::checkpoint::inspect::verify(dir)?);
            }
            Ok(())
        }
        Cmd::Bench {
            what,
            json,
            dtype,
            force,
            profile,
        } => {
            if force.iter().any(|f| f == "help") {
                for (name, what) in moto::gpu::KernelOverrides::NAMES {
                    println!("  {name:<22} {what}");
                }
                return Ok(());
            }
            let json = match what {
                None => *json,
                Some(
                    BenchWhat::Tokenizer { json }
                    | BenchWhat::Gpt { json }
                    | BenchWhat::Policy { json }
                    | BenchWhat::Kernels { json, .. },
                ) => *json,
            };
            let weights = cli::options::weights_dir();
            let stages = matches!(
                what,
                None | Some(BenchWhat::Gpt { .. } | BenchWhat::Policy { .. })
            );
            if stages {
                moto::bench::tokenizer_path(&weights)?;
            }
            let gpu = open(cli)?;
            if !json {
                println!("moto bench on {}", gpu.adapter_name());
            }
            let f16 = matches!(dtype, DTypeArg::F16);
            let print = |r: &moto::bench::Row| print_row(r, json, *profile);
            if let None | Some(BenchWhat::Kernels { .. }) = what {
                let quick = matches!(what, Some(BenchWhat::Kernels { quick: true, .. }));
                moto::bench::kernels(&gpu, quick, print)?;
            }
            if let None | Some(BenchWhat::Tokenizer { .. }) = what {
                moto::bench::tokenizer(&gpu, 5, f16, print)?;
            }
            if stages {
                moto::bench::gpt(&gpu, 5, f16, &weights, print)?;
            }
            Ok(())
        }
    }
}

fn print_row(r: &moto::bench::Row, json: bool, profile: bool) {
    if json {
        println!("{}", serde_json::to_string(r).unwrap_or_default());
    } else {
        println!("{}", moto::bench::format_row(r));
    }
    if let (true, Some(t)) = (profile, &r.profile) {
        println!("{}", t.trim_end());
    }
}

/// What `main` chose for llvmpipe's vector width (see moto::gpu::lavapipe::vectors), for `moto info`.
static VECTOR_WIDTH: std::sync::OnceLock<moto::gpu::lavapipe::vectors::WidthChoice> =
    std::sync::OnceLock::new();

fn main() -> ExitCode {
    // Both change the environment: before any thread exists, and before lavapipe loads.
    cli::options::headless_runtime_dir();
    let width = cli::options::choose_vector_width();
    let _ = VECTOR_WIDTH.set(width);
    let cli = Cli::parse();
    // Output piped into a reader that stops early (`moto info | head`) ends the process as it
    // ends other Unix tools, not in a panic on the closed stdout. Not for the server, where a
    // client gone mid-write must stay an error of that connection.
    #[cfg(unix)]
    if !matches!(cli.cmd, Cmd::Serve { .. }) {
        // SAFETY: sets the disposition of one signal back to the default, before any thread
        // the process starts for its work.
        unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    }
    match run(&cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
