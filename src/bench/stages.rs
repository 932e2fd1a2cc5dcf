//! The model stages at the released sizes with random weights (`moto bench tokenizer`,
//! `moto bench gpt`), each timed against the engine's matmul at the stage's main shape.

use super::*;

/// The engine's matmul at a stage's main shape (M, K, N), random weights read from memory as
/// a stage reads its own (see `RefMatmul::w`), timed in rounds
/// paired with the stage's own runs: on a shared host the speed moves by up to 2x within
/// minutes, so a ratio of two medians measured at different moments says little.
pub struct MainMatmul {
    /// Weights stored as f16, as in the stages compared.
    f16: bool,
    refs: std::collections::HashMap<(usize, usize, usize), RefMatmul>,
}

struct RefMatmul {
    x: Tensor,
    /// Distinct weights of [`REF_WEIGHT_BYTES`] in all, used in turn: a stage reads each of its
    /// weights once per call, from memory, so a reference that reuses one weight from the
    /// host's caches would time a speed no stage can reach.
    w: Vec<PackedWeight>,
    /// ms of one matmul, measured once (sets how many make a submission of a given length).
    est_ms: f64,
}

/// Bytes of distinct weights a reference matmul cycles through: more than a host's last-level
/// cache, as a model's weights are.
const REF_WEIGHT_BYTES: usize = 64 << 20;

/// A stage timed against its reference matmul: median ms of the stage's runs, and the median
/// over rounds of (stage GFLOP/s) / (matmul GFLOP/s) of the same round.
pub struct Paired {
    pub ms: f64,
    /// Fastest and slowest run.
    pub range: [f64; 2],
    pub vs_matmul: f64,
    pub shape: (usize, usize, usize),
    /// Median host ms per run (see [`Row::host_ms`]).
    pub host_ms: f64,
}

impl Paired {
    pub fn apply(&self, r: &mut Row) {
        let (m, k, n) = self.shape;
        r.main_matmul = Some(format!("{m}x{k}x{n}"));
        r.vs_matmul = Some(self.vs_matmul);
        r.host_ms = Some(self.host_ms);
        r.ms_range = Some(self.range);
    }
}

impl MainMatmul {
    pub fn new(f16: bool) -> Self {
        MainMatmul {
            f16,
            refs: Default::default(),
        }
    }

    /// Wall ms of one timed submission of matmuls at `shape` lasting about `target_ms` (built
    /// and warmed up on first use), and how many matmuls it ran.
    fn time_matmuls(
        &mut self,
        gpu: &Arc<Gpu>,
        (m, k, n): (usize, usize, usize),
        target_ms: f64,
    ) -> Result<(f64, usize)> {
        let r = match self.refs.entry((m, k, n)) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                let x = gpu.upload_f32("x", &random_vec(m * k, 1), &[m, k])?;
                let count = (REF_WEIGHT_BYTES / (k * n * if self.f16 { 2 } else { 4 })).max(1);
                let w = (0..count)
                    .map(|i| {
                        PackedWeight::new_as(
                            gpu,
                            "w",
                            &random_vec(k * n, 2 + i as u64),
                            k,
                            n,
                            WeightLayout::OutIn,
                            Some(&random_vec(n, 3)),
                            self.f16,
                        )
                    })
                    .collect::<Result<_>>()?;
                let mut r = RefMatmul { x, w, est_ms: 1.0 };
                submit_matmuls(gpu, &r, 1)?;
                r.est_ms = submit_matmuls(gpu, &r, 1)?;
                e.insert(r)
            }
        };
        let reps = reps_for(r.est_ms, target_ms);
        Ok((submit_matmuls(gpu, r, reps)?, reps))
    }

    /// Times `stage` (`flops` per call) `runs` times after a warm-up call. Each run sits between
    /// two timed submissions of the matmul at `shape`, each about a quarter of the stage's time
    /// (100 ms to 2 s): the host's speed swings within seconds, and a ratio is only as good as
    /// the two sides' sharing the same moments.
    pub fn paired(
        &mut self,
        gpu: &Arc<Gpu>,
        runs: usize,
        flops: f64,
        shape: (usize, usize, usize),
        mut stage: impl FnMut() -> Result<()>,
    ) -> Result<Paired> {
        let (m, k, n) = shape;
        let mm_flops = 2.0 * (m * k * n) as f64;
        let side = |stage_ms: f64| (stage_ms / 4.0).clamp(100.0, 2000.0);
        let t0 = Instant::now();
        stage()?;
        let mut last = t0.elapsed().as_secs_f64() * 1e3; // with pipeline builds: capped by `side`
        let (mut ms, mut ratio, mut host) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..runs.max(1) {
            let (before_ms, before_n) = self.time_matmuls(gpu, shape, side(last))?;
            let (t0, h0) = (Instant::now(), gpu.host_ms());
            stage()?;
            let t = t0.elapsed().as_secs_f64() * 1e3;
            host.push(gpu.host_ms() - h0);
            let (after_ms, after_n) = self.time_matmuls(gpu, shape, side(t))?;
            let mm = (before_ms + after_ms) / (before_n + after_n) as f64;
            ms.push(t);
            ratio.push((flops / t) / (mm_flops / mm));
            last = t;
        }
        Ok(Paired {
            range: range(&ms),
            ms: median(&mut ms),
            vs_matmul: median(&mut ratio),
            shape,
            host_ms: median(&mut host),
        })
    }
}

/// Wall ms of one submission of `reps` matmuls.
fn submit_matmuls(gpu: &Arc<Gpu>, r: &RefMatmul, reps: usize) -> Result<f64> {
    let mut g = gpu.graph();
    for i in 0..reps {
        matmul::matmul(&mut g, &r.x, &r.w[i % r.w.len()], Epilogue::default())?;
    }
    let t0 = Instant::now();
    g.submit()?;
    Ok(t0.elapsed().as_secs_f64() * 1e3)
}

/// FLOPs of a ViT stack over `b` sequences of `n` tokens (matmuls + QKᵀ + PV).
pub fn vit_flops(v: &crate::config::VitStack, b: usize, n: usize) -> f64 {
    vit_flops_keep(v, b, n, n)
}

/// [`vit_flops`] with the last layer computing only `keep` rows per sequence (QKV over all n).
pub fn vit_flops_keep(v: &crate::config::VitStack, b: usize, n: usize, keep: usize) -> f64 {
    let (h, f) = (v.hidden as f64, v.intermediate as f64);
    let layer =
        |n: f64, q: f64| 6.0 * n * h * h + 2.0 * q * h * h + 4.0 * q * h * f + 4.0 * q * n * h;
    let (n, keep) = (n as f64, keep as f64);
    b as f64
        * (v.layers.saturating_sub(1) as f64 * layer(n, n)
            + if v.layers > 0 { layer(n, keep) } else { 0.0 })
}

/// FLOPs of the MAE on one frame: the ViT over the patches and `[CLS]`, and the patch embedding.
pub fn mae_flops(c: &crate::config::MaeConfig) -> f64 {
    vit_flops(&c.vit, 1, c.num_patches() + 1)
        + 2.0 * (c.num_patches() * c.channels * c.patch_size.pow(2) * c.vit.hidden) as f64
}

/// One stage row: median ms of `runs` timed submissions after a warm-up, each paired with a
/// run of the matmul at `main` (the stage's main shape), GFLOP/s, dispatches.
pub fn stage_row(
    gpu: &Arc<Gpu>,
    mm: &mut MainMatmul,
    stage: &str,
    flops: f64,
    runs: usize,
    main: (usize, usize, usize),
    mut body: impl FnMut(&mut Graph) -> Result<()>,
) -> Result<Row> {
    let mut g = gpu.graph();
    body(&mut g)?;
    let dispatches = g.dispatch_count();
    drop(g);
    let paired = mm.paired(gpu, runs, flops, main, || {
        let mut g = gpu.graph();
        body(&mut g)?;
        g.submit().map(drop)
    })?;
    let (share, profile) = matmul_share(gpu, &mut body)?;
    let ms = paired.ms;
    let mut r = Row {
        kernel: stage.into(),
        ms,
        gflops: Some(flops / (ms * 1e6)),
        dispatches: Some(dispatches),
        submissions: Some(1),
        matmul_share: share,
        profile,
        gpu_mib: Some(gpu_mib(gpu)),
        rss_mib: peak_rss_mib(),
        ..Row::on(gpu, "")
    };
    paired.apply(&mut r);
    Ok(r)
}

/// Weight storage of the model stages: f16 where asked for, the adapter has SHADER_F16 and the
/// device was not opened with `f32_weights`, as `Weights` decides when a model loads.
fn stage_dtype(gpu: &Gpu, f16: bool) -> &'static str {
    if f16 && gpu.caps.f16 && !gpu.f32_weights {
        "f16"
    } else {
        "f32"
    }
}

/// `moto bench tokenizer`: MAE on one frame, M-Former + VQ on one pair, decode of one frame, at
/// the released sizes with random weights (stored as f16 with `f16`, where the adapter can).
pub fn tokenizer(
    gpu: &Arc<Gpu>,
    runs: usize,
    f16: bool,
    mut on_row: impl FnMut(&Row),
) -> Result<Vec<Row>> {
    use crate::config::{presets, Converted, Model, Sources, FORMAT_VERSION};
    use crate::models::tokenizer::LatentMotionTokenizer;
    use crate::ops::{matmul::Act, vq};
    reset_peak_rss();
    let dtype = stage_dtype(gpu, f16);
    let cfg = presets::tokenizer();
    let conv = Converted {
        format_version: FORMAT_VERSION,
        dtype: dtype.into(),
        model: Model::LatentMotionTokenizer(cfg.clone()),
        sources: Sources::default(),
        mae_prefix: "image_encoder.".into(),
        t5_prefix: None,
        checksums: Default::default(),
    };
    let m = LatentMotionTokenizer::from_weights(
        gpu,
        &conv,
        crate::checkpoint::random_weights(&conv, 1),
    )?;
    let s = cfg.mae.image_size;
    let ch = cfg.mae.channels;
    let frame = gpu.upload_f32("frame", &random_vec(ch * s * s, 2), &[1, ch, s, s])?;
    let pair = gpu.upload_f32("pair", &random_vec(2 * ch * s * s, 3), &[2, ch, s, s])?;
    let t = cfg.mae.num_patches() + 1;
    let mae_flops = mae_flops(&cfg.mae);
    let mut rows = Vec::new();
    let mut mm = MainMatmul::new(dtype == "f16");
    let mut r = stage_row(
        gpu,
        &mut mm,
        "tokenizer.mae (1 frame)",
        mae_flops,
        runs,
        (t, cfg.mae.vit.hidden, cfg.mae.vit.intermediate),
        |g| m.image_encoder.forward(g, &frame).map(drop),
    )?;
    r.weights = Some(dtype.into());
    on_row(&r);
    rows.push(r);
    let mut g = gpu.graph();
    let feats = m.image_encoder.forward(&mut g, &pair)?;
    g.submit()?;
    let mf = &cfg.m_former;
    let mf_flops = vit_flops_keep(&mf.vit, 1, m.m_former.seq_len(), mf.query_num)
        + 2.0 * (2 * t * mf.input_hidden * mf.vit.hidden) as f64;
    let mf_main = (m.m_former.seq_len(), mf.vit.hidden, mf.vit.intermediate);
    let mut r = stage_row(
        gpu,
        &mut mm,
        "tokenizer.m_former+vq (1 pair)",
        mf_flops,
        runs,
        mf_main,
        |g| {
            let o = m.m_former.forward(g, &feats, 2, false)?;
            let z = m.vq_down_0.forward(g, &o.queries, Some(Act::Tanh), None)?;
            let z = m.vq_down_2.forward(g, &z, None, None)?;
            vq::nearest(g, &z, &m.codebook, false).map(drop)
        },
    )?;
    r.weights = Some(dtype.into());
    on_row(&r);
    rows.push(r);
    let d = &cfg.decoder;
    let codes = gpu.upload_f32(
        "codes",
        &random_vec(d.query_num * cfg.codebook_dim, 4),
        &[d.query_num, cfg.codebook_dim],
    )?;
    let dec_flops = vit_flops(&d.vit, 1, d.num_patches)
        + 2.0
            * (d.num_patches * d.vit.hidden * (d.channels * d.patch_size.pow(2) * 2)
                + d.query_num * d.vit.hidden * d.vit.hidden) as f64;
    let mut r = stage_row(
        gpu,
        &mut mm,
        "tokenizer.decode (1 frame)",
        dec_flops,
        runs,
        (d.num_patches, d.vit.hidden, d.vit.intermediate),
        |g| m.decoder.forward(g, &frame, &codes).map(drop),
    )?;
    r.weights = Some(dtype.into());
    on_row(&r);
    rows.push(r);
    Ok(rows)
}

/// GPT-trunk FLOPs for one pass over N tokens (moto-architecture.md §9).
pub fn gpt_flops(c: &crate::config::MotoGptConfig, n: usize, lang: usize) -> f64 {
    gpt_flops_keep(c, n, lang, n)
}

/// [`gpt_flops`] with the last layer computing only the last `keep` rows past their keys and
/// values (`MotoGpt::forward_rows_keep`).
pub fn gpt_flops_keep(c: &crate::config::MotoGptConfig, n: usize, lang: usize, keep: usize) -> f64 {
    let g = &c.gpt;
    let (e, f) = (g.n_embd as f64, g.n_inner as f64);
    // Query q of n attends to at most n keys; causal masking is not subtracted (as before).
    let layer =
        |n: f64, q: f64| 6.0 * n * e * e + 2.0 * q * e * e + 4.0 * q * e * f + 4.0 * q * n * e;
    let (nf, kf) = (n as f64, keep as f64);
    let trunk = g.n_layer.saturating_sub(1) as f64 * layer(nf, nf)
        + if g.n_layer > 0 { layer(nf, kf) } else { 0.0 };
    let embeds = 2.0
        * (lang * c.lang_feat_dim * c.hidden_size
            + (c.mae.num_patches() + 1) * c.patch_feat_dim * c.hidden_size) as f64;
    trunk + embeds
}

/// The T5 tokenizer [`gpt`] reads: the one shipped with the demo models in `weights` (the
/// benchmark's weights are random). Checked before a run, so a relocated binary fails before
/// it benchmarks.
pub fn tokenizer_path(weights: &std::path::Path) -> Result<std::path::PathBuf> {
    let path = weights.join("demo/moto_gpt_pretrained/tokenizer.json");
    if !path.exists() {
        return Err(Error::file(&path, "the GPT benchmark reads the shipped T5 tokenizer; point MOTO_WEIGHTS at the weights/ folder of the source tree"));
    }
    Ok(path)
}

/// `moto bench gpt` / `moto bench policy`: T5, MAE, one GPT pass, a policy step (MLMP 1) and a
/// greedy 2-step latent decode with and without the KV cache, at the released sizes with random
/// weights (a 12-token instruction), stored as f16 with `f16` where the adapter can; the T5
/// tokenizer is the one shipped in `weights` ([`tokenizer_path`]).
pub fn gpt(
    gpu: &Arc<Gpu>,
    runs: usize,
    f16: bool,
    weights: &std::path::Path,
    mut on_row: impl FnMut(&Row),
) -> Result<Vec<Row>> {
    use crate::config::{presets, Converted, Model, Sources, FORMAT_VERSION};
    use crate::models::moto_gpt::MotoGpt;
    use crate::models::text::TextTokenizer;
    use crate::pipelines::generate::{decode_step, full_forward, greedy_steps, Decoding};
    use crate::pipelines::policy::{Policy, PolicyOptions};
    reset_peak_rss();
    let dtype = stage_dtype(gpu, f16);
    let tok_path = tokenizer_path(weights)?;
    let mk = |act_pred: bool, chunk: usize| -> Result<MotoGpt> {
        let conv = Converted {
            format_version: FORMAT_VERSION,
            dtype: dtype.into(),
            model: Model::MotoGpt(presets::moto_gpt(act_pred, chunk)),
            sources: Sources::default(),
            mae_prefix: "model_vision.".into(),
            t5_prefix: Some("model_lang.".into()),
            checksums: Default::default(),
        };
        MotoGpt::from_weights(
            gpu,
            &conv,
            crate::checkpoint::random_weights(&conv, 7),
            TextTokenizer::load(&tok_path)?,
        )
    };
    let instruction = "pick up the red block and put it in the drawer";
    let mut rows = Vec::new();
    let mut emit = |r: Row, rows: &mut Vec<Row>| {
        let r = Row {
            weights: Some(dtype.into()),
            ..r
        };
        on_row(&r);
        rows.push(r);
    };
    let t0 = Instant::now();
    let policy = Policy::new(
        mk(true, 3)?,
        PolicyOptions {
            chunk: Some(5),
            ..Default::default()
        },
    )?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let m = &policy.gpt;
    let (s, ch) = (m.image_size(), m.cfg.mae.channels);
    let frame = random_vec(ch * s * s, 11);
    emit(
        row(
            gpu,
            "policy build (random host weights: generate, pack, upload)",
            load_ms,
            None,
            String::new(),
        ),
        &mut rows,
    );
    // First call: every pipeline of the step is built (in parallel) and compiled by the driver,
    // but those that earlier tables on this device built already (counted apart).
    let (t0, cached) = (Instant::now(), gpu.pipeline_count());
    policy.step_in(&mut Default::default(), &frame, instruction)?;
    let built = gpu.pipeline_count() - cached;
    emit(
        row(
            gpu,
            "policy first step (pipelines built + compiled)",
            t0.elapsed().as_secs_f64() * 1e3,
            None,
            format!("{built} pipelines new, {cached} built before"),
        ),
        &mut rows,
    );
    let ids = m.text.encode(instruction)?;
    let l = ids.len();
    let ones = vec![1u32; l];
    let t5_flops = 2.0
        * m.cfg.t5.layers as f64
        * (l * m.cfg.t5.d_model * (4 * m.cfg.t5.heads * m.cfg.t5.d_kv + 2 * m.cfg.t5.d_ff)) as f64;
    let mut mm = MainMatmul::new(dtype == "f16");
    let t5 = || {
        let mut g = gpu.graph();
        m.model_lang.forward(&mut g, &ids, &ones, 1, l)?;
        g.submit().map(drop)
    };
    let pr = mm.paired(
        gpu,
        runs,
        t5_flops,
        (l, m.cfg.t5.d_model, m.cfg.t5.d_ff),
        t5,
    )?;
    let mut r = row(
        gpu,
        "t5 (L tokens)",
        pr.ms,
        Some(t5_flops),
        format!("L = {l}"),
    )
    .with(census(gpu, t5)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let px = gpu.upload_f32("frame", &frame, &[1, ch, s, s])?;
    let mae_flops = mae_flops(&m.cfg.mae);
    let mae = || {
        let mut g = gpu.graph();
        m.model_vision.forward(&mut g, &px)?;
        g.submit().map(drop)
    };
    let mae_main = (
        m.cfg.mae.num_patches() + 1,
        m.cfg.mae.vit.hidden,
        m.cfg.mae.vit.intermediate,
    );
    let pr = mm.paired(gpu, runs, mae_flops, mae_main, mae)?;
    let mut r =
        row(gpu, "mae (1 frame)", pr.ms, Some(mae_flops), String::new()).with(census(gpu, mae)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let p = m.prepare(&frame, instruction, false)?;
    let n = p.layout.n;
    let zeros = vec![0u32; m.cfg.sequence_length * m.cfg.per_latent_motion_len];
    let pass = || full_forward(m, &p, &zeros, false).map(drop);
    let flops = gpt_flops_keep(&m.cfg, n, 0, n - p.layout.n_cond)
        - 2.0 * ((m.cfg.mae.num_patches() + 1) * m.cfg.patch_feat_dim * m.cfg.hidden_size) as f64;
    let pr = mm.paired(
        gpu,
        runs,
        flops,
        (n, m.cfg.gpt.n_embd, m.cfg.gpt.n_inner),
        pass,
    )?;
    let mut r = row(
        gpu,
        "gpt pass (RT-1 layout)",
        pr.ms,
        Some(flops),
        format!("N = {n}"),
    )
    .with(census(gpu, pass)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let step = || {
        policy
            .step_in(&mut Default::default(), &frame, instruction)
            .map(drop)
    };
    let acts = m.cfg.sequence_length * m.cfg.chunk_size;
    let step_flops = mae_flops + gpt_flops_keep(&m.cfg, p.layout.n_cond + acts, l, acts);
    let pr = mm.paired(gpu, runs, step_flops, mae_main, step)?;
    let mut r = row(
        gpu,
        "policy step (MLMP 1)",
        pr.ms,
        Some(step_flops),
        "T5 cached per instruction; latent slots left out".into(),
    )
    .with(census(gpu, step)?);
    pr.apply(&mut r);
    emit(r, &mut rows);
    let mut policy = policy;
    policy.opts.mlmp = 0;
    let step0 = || {
        policy
            .step_in(&mut Default::default(), &frame, instruction)
            .map(drop)
    };
    let timed = time_fn(runs, step0)?;
    emit(
        timed_row(
            gpu,
            "policy step (MLMP 0: greedy latents, KV cache)",
            timed,
            None,
            "actions from the decoding rows".into(),
        )
        .with(census(gpu, step0)?),
        &mut rows,
    );
    drop(policy);
    let pre = mk(false, 3)?;
    let pp = pre.prepare(&frame, instruction, false)?;
    let decode = |kv: bool| -> Result<(f64, [f64; 2])> {
        time_fn(runs, || {
            greedy_steps(&pre, &pp, &zeros, 0..pre.cfg.sequence_length, kv).map(drop)
        })
    };
    let beam_step = || decode_step(&pre, &pp, &zeros, 0, &Decoding::Beam(5), true).map(drop);
    let beam = time_fn(runs, beam_step)?;
    emit(
        timed_row(
            gpu,
            "beam-5 step, KV cache",
            beam,
            None,
            "selection on the GPU".into(),
        )
        .with(census(gpu, beam_step)?),
        &mut rows,
    );
    let with = decode(true)?;
    let without = decode(false)?;
    let c = census(gpu, || {
        greedy_steps(&pre, &pp, &zeros, 0..pre.cfg.sequence_length, true).map(drop)
    })?;
    let speedup = without.0 / with.0;
    let kv_row = timed_row(
        gpu,
        "greedy 2-step decode, KV cache",
        with,
        None,
        format!("{speedup:.1}x faster than full recompute"),
    )
    .with(c);
    emit(
        Row {
            speedup: Some(speedup),
            ..kv_row
        },
        &mut rows,
    );
    emit(
        timed_row(
            gpu,
            "greedy 2-step decode, no KV cache",
            without,
            Some(16.0 * gpt_flops(&pre.cfg, pp.layout.n, 0)),
            "16 full GPT passes (official flow)".into(),
        ),
        &mut rows,
    );
    Ok(rows)
}
