//! Latent-motion decoding with Moto-GPT (greedy, deterministic beam search, sampling), with a
//! prefix KV cache or the official full recompute, and the official generation loop.

use crate::error::{Error, Result};
use crate::gpu::{DType, Graph, Outputs, ReadHandle, Tensor};
use crate::models::moto_gpt::{KvState, MotoGpt, Prepared};
use crate::models::tokenizer::LatentMotionTokenizer;
use crate::ops::elementwise::{copy_box, CopyBox};
use crate::ops::{beam, embed, softmax};

/// How to pick latent ids.
#[derive(Clone, Debug, PartialEq)]
pub enum Decoding {
    /// argmax of the softmax, first index on ties (the official default).
    Greedy,
    /// Deterministic beam search with log(softmax) scores.
    Beam(usize),
    /// Multinomial sampling (`beams` candidates without replacement, as the official
    /// `sample=True` path), after temperature, top-k and top-p filtering. Reproducible for a
    /// seed (a counter-based hash on the GPU, not torch's RNG).
    Sample {
        beams: usize,
        temperature: f32,
        top_k: usize,
        top_p: f32,
        seed: u64,
    },
}

/// The decoded ids of one step and, for greedy, the head logits of each of its slots.
#[derive(Clone, Debug)]
pub struct StepIds {
    pub ids: Vec<u32>,
    /// (per_latent_motion_len, C) logits of the greedy steps (empty for beam / sampling).
    pub logits: Vec<f32>,
}

/// One forward over full sequences: latent logits of every step and raw action outputs.
#[derive(Clone, Debug, Default)]
pub struct FullOut {
    /// (t, per_latent, C): slot g of step s scores id g of step s.
    pub latent_logits: Vec<f32>,
    /// (t·chunk, act_dim − 1) and (t·chunk, 1); empty for pre-trained models.
    pub arm: Vec<f32>,
    pub gripper: Vec<f32>,
    /// With `dump`: stacked inputs (N, h), mask (N, N), last hidden state (N, h).
    pub stacked: Vec<f32>,
    pub mask: Vec<u32>,
    pub hidden: Vec<f32>,
}

/// Readbacks of a recorded [`full_forward_in`].
pub struct FullHandles {
    logits: Option<ReadHandle>,
    act: Option<(ReadHandle, ReadHandle)>,
    dumps: Option<(ReadHandle, ReadHandle, ReadHandle)>,
}

impl FullHandles {
    pub fn collect(&self, out: &Outputs) -> FullOut {
        let mut r = FullOut {
            latent_logits: self.logits.map(|h| out.f32(h)).unwrap_or_default(),
            ..Default::default()
        };
        if let Some((a, gr)) = self.act {
            r.arm = out.f32(a);
            r.gripper = out.f32(gr);
        }
        if let Some((x, mk, h)) = self.dumps {
            r.stacked = out.f32(x);
            r.mask = out.u32(mk);
            r.hidden = out.f32(h);
        }
        r
    }
}

/// Records a teacher-forced forward of one sequence with `ids` ((t·per_latent) u32 on the GPU)
/// in the latent slots into `g`.
pub fn full_forward_in(
    m: &MotoGpt,
    g: &mut Graph,
    p: &Prepared,
    idt: &Tensor,
    dump: bool,
) -> Result<FullHandles> {
    let lay = p.layout;
    let nl = m.cfg.per_latent_motion_len;
    let x = m.assemble(g, p, idt, 1, lay.n)?;
    let kv = m.kv_state(g, p, 1)?;
    // Every row read lies past the condition tokens; a dump keeps them all.
    let first = if dump {
        0
    } else {
        lay.pos(0, 0).min(lay.n - 1)
    };
    let hid = m.forward_rows_keep(g, p, &kv, &x, 0, lay.n, lay.n - first)?;
    let logits = if lay.n_lat > 0 {
        let rows = m.pick_rows(
            g,
            &hid,
            1,
            lay.n - first,
            lay.pos(0, 0) - first,
            nl,
            lay.n_tok,
            lay.steps,
        )?;
        let l = m.latent_logits(g, &rows)?;
        Some(g.read(&l))
    } else {
        None
    };
    let act = if lay.chunk > 0 {
        let rows = m.pick_rows(
            g,
            &hid,
            1,
            lay.n - first,
            lay.pos(0, lay.n_lat) - first,
            lay.chunk,
            lay.n_tok,
            lay.steps,
        )?;
        let (arm, grip) = m.action_head(g, &rows)?;
        Some((g.read(&arm), g.read(&grip)))
    } else {
        None
    };
    let dumps = dump.then(|| (g.read(&x), g.read(&p.mask), g.read(&hid)));
    Ok(FullHandles { logits, act, dumps })
}

/// Teacher-forced forward of one sequence with `ids` (t·per_latent) in the latent slots.
pub fn full_forward(m: &MotoGpt, p: &Prepared, ids: &[u32], dump: bool) -> Result<FullOut> {
    let idt = m.upload_ids(ids)?;
    let mut g = m.gpu.graph();
    let h = full_forward_in(m, &mut g, p, &idt, dump)?;
    Ok(h.collect(&g.submit()?))
}

fn check_step(m: &MotoGpt, p: &Prepared, ids: &[u32], s: usize) -> Result<()> {
    if s >= p.layout.steps || ids.len() != p.layout.steps * m.cfg.per_latent_motion_len {
        return Err(Error::input(format!(
            "decoding step {s} with {} ids for {} steps",
            ids.len(),
            p.layout.steps
        )));
    }
    Ok(())
}

/// Greedy ids of step `s` given `ids` (earlier steps filled; t·per_latent values), all on the
/// GPU in one submission. `kv_cache`: one prefix pass then one incremental row per id; else the
/// official flow, a full forward per id.
pub fn greedy_step(
    m: &MotoGpt,
    p: &Prepared,
    ids: &[u32],
    s: usize,
    kv_cache: bool,
) -> Result<StepIds> {
    Ok(greedy_steps(m, p, ids, s..s + 1, kv_cache)?.swap_remove(0))
}

/// Greedy ids of `steps` in order (each conditioned on the ones before), in one submission.
/// With the KV cache the prefix is computed once: after a step's last id, only the rows up to
/// the next latent query are added (its last latent token, its action queries, the query).
pub fn greedy_steps(
    m: &MotoGpt,
    p: &Prepared,
    ids: &[u32],
    steps: std::ops::Range<usize>,
    kv_cache: bool,
) -> Result<Vec<StepIds>> {
    if steps.is_empty() {
        return Ok(Vec::new());
    }
    check_step(m, p, ids, steps.end - 1)?;
    let idt = m.upload_ids(ids)?;
    let mut g = m.gpu.graph();
    let (out_ids, logits) = greedy_steps_in(m, &mut g, p, &idt, steps.clone(), kv_cache)?;
    let hi = g.read(&out_ids);
    let out = g.submit()?;
    Ok(collect_steps(m, &out, hi, &logits, steps))
}

/// Per-step ids and logits from the readbacks of [`greedy_steps_in`].
pub fn collect_steps(
    m: &MotoGpt,
    out: &Outputs,
    ids: ReadHandle,
    logits: &[ReadHandle],
    steps: std::ops::Range<usize>,
) -> Vec<StepIds> {
    let nl = m.cfg.per_latent_motion_len;
    let c = m.cfg.codebook_size;
    let all = out.u32(ids);
    let flat: Vec<f32> = logits.iter().flat_map(|&h| out.f32(h)).collect();
    steps
        .enumerate()
        .map(|(k, s)| StepIds {
            ids: all[s * nl..(s + 1) * nl].to_vec(),
            logits: flat[k * nl * c..(k + 1) * nl * c].to_vec(),
        })
        .collect()
}

/// Records greedy decoding of `steps` into `g`; `idt` holds the ids of earlier steps. Returns
/// the full (t·per_latent) ids with `steps` filled, on the GPU, and the logits readbacks.
pub fn greedy_steps_in(
    m: &MotoGpt,
    g: &mut Graph,
    p: &Prepared,
    idt: &Tensor,
    steps: std::ops::Range<usize>,
    kv_cache: bool,
) -> Result<(Tensor, Vec<ReadHandle>)> {
    greedy_decode_in(m, g, p, idt, steps, kv_cache, false).map(|d| (d.ids, d.logits))
}

/// What [`greedy_decode_in`] recorded.
pub struct Decoded {
    /// (t·per_latent) ids with the decoded steps filled, on the GPU.
    pub ids: Tensor,
    /// Logits readbacks, one per decoded id.
    pub logits: Vec<ReadHandle>,
    /// With `actions`: the hidden states of every step's action queries, (t·chunk, h), in the
    /// sequence the decoded ids make.
    pub action_rows: Option<Tensor>,
}

/// [`greedy_steps_in`]; with `actions` (KV cache, every step decoded) it also keeps the action
/// query rows that decoding computes on the way and adds the last step's, so a fine-tuned
/// policy needs no second pass over the sequence: every row's keys and values are already in
/// the cache, and no row attends to an action query, so these rows are those of a full pass.
pub fn greedy_decode_in(
    m: &MotoGpt,
    g: &mut Graph,
    p: &Prepared,
    idt: &Tensor,
    steps: std::ops::Range<usize>,
    kv_cache: bool,
    actions: bool,
) -> Result<Decoded> {
    let lay = p.layout;
    if actions
        && (!kv_cache || lay.chunk == 0 || m.ln_action_queries.is_none() || steps != (0..lay.steps))
    {
        return Err(Error::input("action rows from decoding need the KV cache, a fine-tuned model and every step decoded"));
    }
    let nl = m.cfg.per_latent_motion_len;
    let hsz = m.cfg.hidden_size;
    if steps.end > lay.steps || lay.n_lat == 0 || idt.numel() != lay.steps * nl {
        return Err(Error::input(format!(
            "greedy decoding of steps {steps:?} in a layout of {} steps",
            lay.steps
        )));
    }
    let mut logits = Vec::with_capacity(steps.len() * nl);
    let out_ids = g.gpu.alloc(&[lay.steps * nl], DType::U32)?;
    copy_box(
        g,
        idt,
        &out_ids,
        &CopyBox {
            n: [1, 1, 1, lay.steps * nl],
            src_strides: [0, 0, 0, 1],
            src_off: 0,
            dst_strides: [0, 0, 0, 1],
            dst_off: 0,
        },
    )?;
    let idt = &out_ids;
    let put_id = |g: &mut Graph, id: &Tensor, dst: &Tensor, at: usize| {
        copy_box(
            g,
            id,
            dst,
            &CopyBox {
                n: [1, 1, 1, 1],
                src_strides: [0; 4],
                src_off: 0,
                dst_strides: [0; 4],
                dst_off: at,
            },
        )
    };
    let action_rows = if actions {
        Some(g.gpu.alloc(&[lay.steps * lay.chunk, hsz], DType::F32)?)
    } else {
        None
    };
    if kv_cache {
        let p0 = lay.pos(steps.start, 0) + 1;
        let x = m.assemble(g, p, idt, 1, p0)?;
        let kv = m.kv_state(g, p, 1)?;
        // Only the prefix's last row (the latent query) is read past its keys and values.
        let mut row = m.forward_rows_keep(g, p, &kv, &x, 0, p0, 1)?;
        for s in steps.clone() {
            let mut last = None;
            for j in 0..nl {
                let l = m.latent_logits(g, &row)?;
                let id = softmax::argmax(g, &l)?;
                put_id(g, &id, &out_ids, s * nl + j)?;
                logits.push(g.read(&l));
                if j + 1 < nl {
                    let xe = embed::gather(g, &m.ln_latent_table, &id)?;
                    row = m.forward_rows(g, p, &kv, &xe, lay.pos(s, j + 1), 1)?;
                }
                last = Some(id);
            }
            if s + 1 < steps.end || action_rows.is_some() {
                // Rows pos(s, nl) ..= pos(s+1, 0): the last latent token, action queries, next
                // query (none after the last step).
                let next = s + 1 < steps.end;
                let r = lay.n_tok - nl + next as usize;
                let x = g.gpu.alloc(&[r, hsz], DType::F32)?;
                let last = embed::gather(g, &m.ln_latent_table, last.as_ref().unwrap_or(&out_ids))?;
                copy_box(
                    g,
                    &last,
                    &x,
                    &CopyBox {
                        n: [1, 1, 1, hsz],
                        src_strides: [0, 0, 0, 1],
                        src_off: 0,
                        dst_strides: [0, 0, 0, 1],
                        dst_off: 0,
                    },
                )?;
                if let Some(aq) = &m.ln_action_queries {
                    copy_box(
                        g,
                        aq,
                        &x,
                        &CopyBox {
                            n: [1, 1, lay.chunk, hsz],
                            src_strides: [0, 0, hsz, 1],
                            src_off: s * lay.chunk * hsz,
                            dst_strides: [0, 0, hsz, 1],
                            dst_off: hsz,
                        },
                    )?;
                }
                if next {
                    copy_box(
                        g,
                        &m.ln_latent_query,
                        &x,
                        &CopyBox {
                            n: [1, 1, 1, hsz],
                            src_strides: [0, 0, 0, 1],
                            src_off: 0,
                            dst_strides: [0, 0, 0, 1],
                            dst_off: (r - 1) * hsz,
                        },
                    )?;
                }
                let hid = m.forward_rows(g, p, &kv, &x, lay.pos(s, nl), r)?;
                if let Some(a) = &action_rows {
                    copy_box(
                        g,
                        &hid,
                        a,
                        &CopyBox {
                            n: [1, 1, lay.chunk, hsz],
                            src_strides: [0, 0, hsz, 1],
                            src_off: hsz,
                            dst_strides: [0, 0, hsz, 1],
                            dst_off: s * lay.chunk * hsz,
                        },
                    )?;
                }
                if next {
                    row = m.pick_rows(g, &hid, 1, r, r - 1, 1, 0, 1)?;
                }
            }
        }
    } else {
        for s in steps.clone() {
            for j in 0..nl {
                let x = m.assemble(g, p, idt, 1, lay.n)?;
                let kv = m.kv_state(g, p, 1)?;
                let hid = m.forward_rows(g, p, &kv, &x, 0, lay.n)?;
                let row = m.pick_rows(g, &hid, 1, lay.n, lay.pos(s, j), 1, 0, 1)?;
                let l = m.latent_logits(g, &row)?;
                let id = softmax::argmax(g, &l)?;
                put_id(g, &id, &out_ids, s * nl + j)?;
                logits.push(g.read(&l));
            }
        }
    }
    Ok(Decoded {
        ids: out_ids,
        logits,
        action_rows,
    })
}

/// Reorders rows `rows` of the KV cache `src` into `dst` by the beams' parents: beam b gets
/// those rows of beam `parent[b]` (one gather per layer, on the GPU); other rows of `dst` stay.
fn reorder_kv(
    g: &mut Graph,
    src: &KvState,
    dst: &KvState,
    parent: &Tensor,
    n: usize,
    rows: std::ops::Range<usize>,
) -> Result<()> {
    for (s, d) in src.qkv.iter().zip(&dst.qkv) {
        let w = s.cols();
        embed::gather_window_into(
            g,
            &s.reshape(&[src.batch, n * w])?,
            parent,
            d,
            rows.start * w..rows.end * w,
        )?;
    }
    Ok(())
}

/// Beam search or sampling for step `s`: every position's candidate selection runs on the GPU
/// (ops::beam), the KV cache follows the beams, and the whole step is one submission.
pub fn search_step(
    m: &MotoGpt,
    p: &Prepared,
    ids: &[u32],
    s: usize,
    decoding: &Decoding,
    kv_cache: bool,
) -> Result<StepIds> {
    check_step(m, p, ids, s)?;
    let (k, sample) = match decoding {
        Decoding::Greedy => return greedy_step(m, p, ids, s, kv_cache),
        Decoding::Beam(k) => (*k, None),
        Decoding::Sample {
            beams,
            temperature,
            top_k,
            top_p,
            seed,
        } => (*beams, Some((*temperature, *top_k, *top_p, *seed))),
    };
    let lay = p.layout;
    let (nl, c) = (m.cfg.per_latent_motion_len, m.cfg.codebook_size);
    if k == 0 || k > c.min(beam::MAX_BEAMS) {
        return Err(Error::input(format!(
            "beam size {k} must be in 1..={}",
            c.min(beam::MAX_BEAMS)
        )));
    }
    let pick = |j: usize| match sample {
        None => beam::Pick::Best,
        Some((temperature, top_k, top_p, seed)) => beam::Pick::Sample {
            temperature,
            top_k,
            top_p,
            seed,
            stream: (s * nl + j) as u32,
        },
    };
    let idt = m.upload_ids(ids)?;
    let mut g = m.gpu.graph();
    // Position 0: one sequence (every beam is identical so far). With the cache, its rows are
    // the prefix the beams share: computed into sequence 0 of one cache buffer, copied to the
    // other's, and read from there by every beam.
    let p0 = lay.pos(s, 0) + 1;
    enum Mode {
        /// The cache follows the beams, alternating between two buffers (a gather cannot run
        /// in place).
        Cache { cur: KvState, next: KvState },
        /// Full recompute: every beam's whole sequence (its history written into step s) and
        /// one scratch cache reused by every position.
        Full { seqs: Tensor, scratch: KvState },
    }
    let mut mode = if kv_cache {
        Mode::Cache {
            cur: m.kv_state(&g, p, k)?,
            next: m.kv_state(&g, p, k)?,
        }
    } else {
        Mode::Full {
            seqs: m.upload_ids(&ids.repeat(k))?,
            scratch: m.kv_state(&g, p, k)?,
        }
    };
    let (kv1, rows0) = match &mode {
        Mode::Cache { cur, .. } => (cur.first_sequence(), p0),
        Mode::Full { .. } => (m.kv_state(&g, p, 1)?, lay.n),
    };
    let x = m.assemble(&mut g, p, &idt, 1, rows0)?;
    // With the cache, only the prefix's last row (the latent query) is read.
    let keep = if kv_cache { 1 } else { rows0 };
    let hid = m.forward_rows_keep(&mut g, p, &kv1, &x, 0, rows0, keep)?;
    let row = m.pick_rows(
        &mut g,
        &hid,
        1,
        keep,
        lay.pos(s, 0) - (rows0 - keep),
        1,
        0,
        1,
    )?;
    let l = m.latent_logits(&mut g, &row)?;
    let zero = m.gpu.input_f32("beam_scores", &[0.0], &[1])?;
    let empty = m.gpu.input_u32("beam_hist", &vec![0; nl], &[1, nl])?;
    let mut beams = beam::select(&mut g, &l, &zero, &empty, 0, k, pick(0))?;
    if let Mode::Cache { cur, next } = &mut mode {
        // The shared prefix is sequence 0's first p0 rows, contiguous in each layer's tensor:
        // a queue copy (a memcpy on lavapipe, where a gather kernel reads its buffer a lane and
        // a word at a time).
        for (src, dst) in cur.qkv.iter().zip(&next.qkv) {
            g.copy_buffer(src, dst, p0 * src.cols())?;
        }
        cur.shared_prefix = p0;
        next.shared_prefix = p0;
    }
    let per_seq = lay.steps * nl;
    for j in 1..nl {
        let logits = match &mut mode {
            Mode::Cache { cur, next } => {
                // Only the beams' own rows p0.. follow their parents (none yet at j = 1).
                if j > 1 {
                    reorder_kv(&mut g, cur, next, &beams.parent, lay.n, p0..p0 + j - 1)?;
                    std::mem::swap(cur, next);
                }
                let xe = embed::gather(&mut g, &m.ln_latent_table, &beams.tok)?;
                let hid = m.forward_rows(&mut g, p, cur, &xe, p0 + j - 1, 1)?;
                m.latent_logits(&mut g, &hid)?
            }
            Mode::Full { seqs, scratch } => {
                let bx = CopyBox {
                    n: [1, 1, k, j],
                    src_strides: [0, 0, nl, 1],
                    src_off: 0,
                    dst_strides: [0, 0, per_seq, 1],
                    dst_off: s * nl,
                };
                copy_box(&mut g, &beams.hist, seqs, &bx)?;
                let x = m.assemble(&mut g, p, seqs, k, lay.n)?;
                let hid = m.forward_rows(&mut g, p, scratch, &x, 0, lay.n)?;
                let rows = m.pick_rows(&mut g, &hid, k, lay.n, lay.pos(s, j), 1, 0, 1)?;
                m.latent_logits(&mut g, &rows)?
            }
        };
        beams = beam::select(&mut g, &logits, &beams.scores, &beams.hist, j, k, pick(j))?;
    }
    let (hh, hs) = (g.read(&beams.hist), g.read(&beams.scores));
    let out = g.submit()?;
    let (hist, scores) = (out.u32(hh), out.f32(hs));
    // best = argmax(beam_scores): beam 0 (sorted), lowest index on ties.
    let best = (0..scores.len()).fold(0, |b, i| if scores[i] > scores[b] { i } else { b });
    Ok(StepIds {
        ids: hist[best * nl..(best + 1) * nl].to_vec(),
        logits: Vec::new(),
    })
}

/// Decodes step `s` with any strategy.
pub fn decode_step(
    m: &MotoGpt,
    p: &Prepared,
    ids: &[u32],
    s: usize,
    decoding: &Decoding,
    kv_cache: bool,
) -> Result<StepIds> {
    match decoding {
        Decoding::Greedy => greedy_step(m, p, ids, s, kv_cache),
        d => search_step(m, p, ids, s, d, kv_cache),
    }
}

/// One generated frame.
#[derive(Clone, Debug)]
pub struct Generated {
    pub ids: Vec<u8>,
    /// Normalized (3, S, S), unclamped.
    pub frame: Vec<f32>,
}

/// The most frames one generation makes: every frame is held until the end (for the GIF and
/// the output), and the model was trained to predict two steps ahead, not hundreds.
pub const MAX_FRAMES: usize = 256;

/// The official generation loop (latent_motion_generation.py): from `frame`, Moto-GPT decodes
/// `sequence_length` steps per context, each decoded into the next frame by the tokenizer's
/// decoder; the last predicted frame becomes the next context. Returns `n_frames` frames.
#[allow(clippy::too_many_arguments)]
pub fn generate(
    gpt: &MotoGpt,
    tok: &LatentMotionTokenizer,
    frame: &[f32],
    instruction: &str,
    n_frames: usize,
    decoding: &Decoding,
    kv_cache: bool,
    mut on_frame: impl FnMut(usize),
) -> Result<Vec<Generated>> {
    if !(1..=MAX_FRAMES).contains(&n_frames) {
        return Err(Error::input(format!(
            "frames to generate must be in 1..={MAX_FRAMES}, got {n_frames}"
        )));
    }
    if tok.image_size() != gpt.image_size()
        || tok.cfg.codebook_size != gpt.cfg.codebook_size
        || tok.cfg.decoder.query_num != gpt.cfg.per_latent_motion_len
    {
        return Err(Error::input("the tokenizer and the Moto-GPT do not fit each other (image size, codebook or tokens per step differ)"));
    }
    let t = gpt.cfg.sequence_length;
    let nl = gpt.cfg.per_latent_motion_len;
    let mut ids_buf = vec![0u32; t * nl];
    let mut ctx = frame.to_vec();
    let mut cond = frame.to_vec();
    let mut out = Vec::with_capacity(n_frames);
    let mut sample_seed = 0u64;
    while out.len() < n_frames {
        let p = gpt.prepare(&ctx, instruction, false)?;
        let greedy = if *decoding == Decoding::Greedy {
            greedy_steps(gpt, &p, &ids_buf, 0..t, kv_cache)?
        } else {
            Vec::new()
        };
        for s in 0..t {
            let d = match decoding {
                Decoding::Sample {
                    beams,
                    temperature,
                    top_k,
                    top_p,
                    seed,
                } => {
                    sample_seed += 1;
                    Decoding::Sample {
                        beams: *beams,
                        temperature: *temperature,
                        top_k: *top_k,
                        top_p: *top_p,
                        seed: seed.wrapping_mul(1_000_003).wrapping_add(sample_seed),
                    }
                }
                d => d.clone(),
            };
            let step = match greedy.get(s) {
                Some(st) => st.clone(),
                None => decode_step(gpt, &p, &ids_buf, s, &d, kv_cache)?,
            };
            ids_buf[s * nl..(s + 1) * nl].copy_from_slice(&step.ids);
            let ids: Vec<u8> = step.ids.iter().map(|&v| v as u8).collect();
            let next = tok.decode(&[cond], std::slice::from_ref(&ids))?.remove(0);
            cond = next.clone();
            out.push(Generated { ids, frame: next });
            on_frame(out.len());
            if out.len() == n_frames {
                break;
            }
        }
        ctx = cond.clone();
    }
    Ok(out)
}
