//! Moto-GPT: T5 text features + MAE features of one frame → a GPT-2 trunk (no position
//! embeddings) over [lang | patches | obs | t steps × (latent query, latent tokens, action
//! queries)], with the latent-motion head and (fine-tuned) the affine action head.
//!
//! Token embeddings go through `embed_ln` token-wise, so the LN'd latent-code table, latent
//! query and action queries are computed once at load, and the LN'd condition tokens once per
//! (frame, instruction). The GPT keeps each layer's QKV rows in a per-sequence buffer that is
//! also its KV cache: a forward over rows [start, end) reads keys and values of rows [0, end).

use super::mae::Mae;
use super::t5::T5Encoder;
use super::text::TextTokenizer;
use crate::checkpoint::{load_converted, TensorMap};
use crate::config::{Converted, Model, MotoGptConfig};
use crate::error::{Error, Result};
use crate::gpu::{DType, Gpu, Graph, Tensor};
use crate::nn::{act_of, Linear, Norm, Weights};
use crate::ops::attention::{self, Attention, Mask, View};
use crate::ops::elementwise::{copy_box, CopyBox};
use crate::ops::matmul::{self, Act, Epilogue, MatmulArgs, Variant, WeightLayout};
use crate::ops::moto_mask::{moto_mask, MaskSpec};
use crate::ops::{embed, norm};
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, Mutex};

pub struct GptBlock {
    pub ln_1: Norm,
    pub c_attn: Linear,
    pub c_proj: Linear,
    pub ln_2: Norm,
    pub c_fc: Linear,
    pub mlp_c_proj: Linear,
}

/// Positions of one input sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Layout {
    pub lang: usize,
    pub n_cond: usize,
    /// Slots per step: latent query + latent tokens (+ action queries).
    pub n_tok: usize,
    pub n_lat: usize,
    pub steps: usize,
    pub chunk: usize,
    pub n: usize,
}

impl Layout {
    /// Position of slot `g` of step `s`.
    pub fn pos(&self, s: usize, g: usize) -> usize {
        self.n_cond + s * self.n_tok + g
    }
}

/// A frame + instruction made ready for the GPT: LN'd condition tokens and the mask.
#[derive(Debug)]
pub struct Prepared {
    pub layout: Layout,
    /// embed_ln(condition tokens), (n_cond, h).
    pub cond: Tensor,
    /// (N, N) u32 keep mask (before the causal triangle).
    pub mask: Tensor,
    pub lang_ids: Vec<u32>,
    pub mlmp_keep: bool,
}

/// Per-layer QKV rows of B sequences: (B·N, 3h) each; the KV cache.
pub struct KvState {
    pub qkv: Vec<Tensor>,
    pub batch: usize,
    /// Rows below this are a prefix every sequence shares, stored only in sequence 0 (beams).
    pub shared_prefix: usize,
}

impl KvState {
    /// Sequence 0 alone (batch 1), e.g. to compute the prefix the others will share.
    pub fn first_sequence(&self) -> KvState {
        let qkv = self
            .qkv
            .iter()
            .map(|t| t.offset_view(0, &[t.rows() / self.batch.max(1), t.cols()]))
            .collect();
        KvState {
            qkv,
            batch: 1,
            shared_prefix: 0,
        }
    }
}

pub struct MotoGpt {
    pub gpu: Arc<Gpu>,
    pub cfg: MotoGptConfig,
    pub model_lang: T5Encoder,
    pub model_vision: Mae,
    pub text: TextTokenizer,
    pub embed_condition: Tensor,
    pub embed_lang: Linear,
    pub embed_img: Linear,
    pub embed_patch: Linear,
    pub embed_ln: Norm,
    /// embed_ln(embed_latent_motion.weight), (C, h).
    pub ln_latent_table: Tensor,
    /// embed_ln(latent_motion_queries.weight), (h).
    pub ln_latent_query: Tensor,
    /// embed_ln(action_chunk_queries + action_queries), (t·chunk, h); fine-tuned only.
    pub ln_action_queries: Option<Tensor>,
    pub pred_latent_motion_head: Linear,
    pub pred_act_mlps: [Linear; 2],
    pub pred_arm_act: Linear,
    pub pred_gripper_act: Linear,
    pub h: Vec<GptBlock>,
    pub ln_f: Norm,
    act: Act,
    /// embed_lang(T5(instruction)) + condition, per instruction (constant over an episode).
    lang_cache: Mutex<HashMap<String, (Vec<u32>, Tensor)>>,
}

impl MotoGpt {
    pub fn load(gpu: &Arc<Gpu>, dir: &Path) -> Result<Self> {
        let (conv, tensors) = load_converted(dir)?;
        if !matches!(conv.model, Model::MotoGpt(_)) {
            return Err(Error::file(
                dir,
                format!("this is a {} folder, not a Moto-GPT", conv.model.kind()),
            ));
        }
        let text = TextTokenizer::from_bytes(
            &dir.join("tokenizer.json"),
            &crate::checkpoint::read_verified(dir, &conv, "tokenizer.json")?,
        )?;
        Self::from_weights(gpu, &conv, tensors, text)
    }

    /// Like [`Self::load`] with the text tokenizer taken from another folder's tokenizer.json.
    pub fn load_with_tokenizer(gpu: &Arc<Gpu>, dir: &Path, tokenizer_dir: &Path) -> Result<Self> {
        let (conv, tensors) = load_converted(dir)?;
        if !matches!(conv.model, Model::MotoGpt(_)) {
            return Err(Error::file(
                dir,
                format!("this is a {} folder, not a Moto-GPT", conv.model.kind()),
            ));
        }
        let text = TextTokenizer::load(&tokenizer_dir.join("tokenizer.json"))?;
        Self::from_weights(gpu, &conv, tensors, text)
    }

    pub fn from_weights(
        gpu: &Arc<Gpu>,
        conv: &Converted,
        tensors: TensorMap,
        text: TextTokenizer,
    ) -> Result<Self> {
        let cfg = match &conv.model {
            Model::MotoGpt(c) => c.clone(),
            m => {
                return Err(Error::input(format!(
                    "a {} config is not a Moto-GPT",
                    m.kind()
                )))
            }
        };
        let w = Weights::for_model(tensors, conv, gpu);
        let hsz = cfg.hidden_size;
        let eps = cfg.gpt.eps;
        let embed_ln = Norm::layer_norm(gpu, &w, "embed_ln", 1e-5)?;
        // Token-wise LN of fixed embeddings, once (same arithmetic as per call).
        let ln_rows = |name: &str, rows: &[f32], n: usize| -> Result<Tensor> {
            let t = gpu.upload_f32(name, rows, &[n, hsz])?;
            let mut g = gpu.graph();
            let y = norm::layer_norm(
                &mut g,
                &t,
                &embed_ln.weight,
                embed_ln.bias.as_ref().unwrap_or(&embed_ln.weight),
                embed_ln.eps,
            )?;
            let h = g.read(&y);
            let v = g.submit()?.f32(h);
            gpu.upload_f32(name, &v, &[n, hsz])
        };
        let table = w.f32("embed_latent_motion.weight")?;
        let ln_latent_table = ln_rows("ln_latent_table", &table, cfg.codebook_size)?;
        let ln_latent_query = ln_rows(
            "ln_latent_query",
            &w.f32("latent_motion_queries.weight")?,
            1,
        )?
        .reshape(&[hsz])?;
        let ln_action_queries = if cfg.act_pred {
            let chunks = w.f32("action_chunk_queries.weight")?;
            let aq = w.f32("action_queries.weight")?;
            let rows: Vec<f32> = chunks
                .iter()
                .enumerate()
                .map(|(i, v)| v + aq[i % hsz])
                .collect();
            Some(ln_rows(
                "ln_action_queries",
                &rows,
                cfg.sequence_length * cfg.chunk_size,
            )?)
        } else {
            None
        };
        let mut h = Vec::with_capacity(cfg.gpt.n_layer);
        for i in 0..cfg.gpt.n_layer {
            let p = format!("model_causal_transformer.h.{i}");
            h.push(GptBlock {
                ln_1: Norm::layer_norm(gpu, &w, &format!("{p}.ln_1"), eps)?,
                c_attn: Linear::load(gpu, &w, &format!("{p}.attn.c_attn"), WeightLayout::InOut)?,
                c_proj: Linear::load(gpu, &w, &format!("{p}.attn.c_proj"), WeightLayout::InOut)?,
                ln_2: Norm::layer_norm(gpu, &w, &format!("{p}.ln_2"), eps)?,
                c_fc: Linear::load(gpu, &w, &format!("{p}.mlp.c_fc"), WeightLayout::InOut)?,
                mlp_c_proj: Linear::load(gpu, &w, &format!("{p}.mlp.c_proj"), WeightLayout::InOut)?,
            });
        }
        Ok(MotoGpt {
            model_lang: T5Encoder::load(
                gpu,
                &w,
                conv.t5_prefix.as_deref().unwrap_or("model_lang."),
                &cfg.t5,
            )?,
            model_vision: Mae::load(gpu, &w, &conv.mae_prefix, &cfg.mae)?,
            text,
            embed_condition: w.upload(gpu, "embed_condition.weight")?.reshape(&[hsz])?,
            embed_lang: Linear::load(gpu, &w, "embed_lang", WeightLayout::OutIn)?,
            embed_img: Linear::load(gpu, &w, "embed_img", WeightLayout::OutIn)?,
            embed_patch: Linear::load(gpu, &w, "embed_patch", WeightLayout::OutIn)?,
            embed_ln,
            ln_latent_table,
            ln_latent_query,
            ln_action_queries,
            pred_latent_motion_head: Linear::load(
                gpu,
                &w,
                "pred_latent_motion_head",
                WeightLayout::OutIn,
            )?,
            pred_act_mlps: [
                Linear::load(gpu, &w, "pred_act_mlps.0", WeightLayout::OutIn)?,
                Linear::load(gpu, &w, "pred_act_mlps.1", WeightLayout::OutIn)?,
            ],
            pred_arm_act: Linear::load(gpu, &w, "pred_arm_act", WeightLayout::OutIn)?,
            pred_gripper_act: Linear::load(gpu, &w, "pred_gripper_act", WeightLayout::OutIn)?,
            h,
            ln_f: Norm::layer_norm(gpu, &w, "model_causal_transformer.ln_f", eps)?,
            act: act_of(&cfg.gpt.act)?,
            lang_cache: Mutex::new(HashMap::new()),
            gpu: gpu.clone(),
            cfg,
        })
    }

    pub fn image_size(&self) -> usize {
        self.cfg.mae.image_size
    }

    pub fn layout(&self, lang: usize) -> Layout {
        let n_cond = lang + self.cfg.mae.num_patches() + 1;
        let n_lat = 1 + self.cfg.per_latent_motion_len;
        let chunk = if self.cfg.act_pred {
            self.cfg.chunk_size
        } else {
            0
        };
        let n_tok = n_lat + chunk;
        Layout {
            lang,
            n_cond,
            n_tok,
            n_lat,
            steps: self.cfg.sequence_length,
            chunk,
            n: n_cond + self.cfg.sequence_length * n_tok,
        }
    }

    /// Token ids and embed_lang(T5) + condition for an instruction, cached per instruction.
    pub fn language(&self, instruction: &str) -> Result<(Vec<u32>, Tensor)> {
        if let Some(v) = self
            .lang_cache
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(instruction)
        {
            return Ok(v.clone());
        }
        let ids = self.text.encode(instruction)?;
        let lay = self.layout(ids.len());
        if lay.n > self.cfg.gpt.n_positions {
            return Err(Error::input(format!(
                "the instruction has {} tokens: the sequence would be {} tokens, over the model's {}",
                ids.len(),
                lay.n,
                self.cfg.gpt.n_positions
            )));
        }
        let mask = vec![1u32; ids.len()];
        let mut g = self.gpu.graph();
        let t5 = self.model_lang.forward(&mut g, &ids, &mask, 1, ids.len())?;
        let rows = self.embed_lang.w.n;
        let lang = g.gpu.alloc(&[ids.len(), rows], DType::F32)?;
        self.linear_rows(
            &mut g,
            &self.embed_lang,
            &t5,
            &lang,
            ids.len(),
            Some(&self.embed_condition),
        )?;
        g.submit()?;
        let mut cache = self.lang_cache.lock().unwrap_or_else(|p| p.into_inner());
        if cache.len() >= 64 {
            cache.clear();
        }
        cache.insert(instruction.to_string(), (ids.clone(), lang.clone()));
        Ok((ids, lang))
    }

    /// T5 last_hidden_state of an instruction (L, d_model), for dumps.
    pub fn t5_output(&self, instruction: &str) -> Result<Vec<f32>> {
        let ids = self.text.encode(instruction)?;
        let mut g = self.gpu.graph();
        let y = self
            .model_lang
            .forward(&mut g, &ids, &vec![1; ids.len()], 1, ids.len())?;
        let h = g.read(&y);
        Ok(g.submit()?.f32(h))
    }

    /// y rows = x·W + b (+ the row `add` broadcast to every row).
    fn linear_rows(
        &self,
        g: &mut Graph,
        l: &Linear,
        x: &Tensor,
        y: &Tensor,
        m: usize,
        add: Option<&Tensor>,
    ) -> Result<()> {
        matmul::record(
            g,
            &MatmulArgs {
                x,
                w: &l.w,
                y,
                m,
                batch: 1,
                ldx: l.w.k,
                ldy: l.w.n,
                sx: 0,
                sb: 0,
                sy: 0,
                ldr: 0,
                sr: 0,
                epi: Epilogue {
                    act: None,
                    residual: add,
                },
                variant: Variant::Auto,
            },
        )
    }

    /// Condition tokens for `frame` (normalized (3, S, S)) and `instruction`; `mlmp_keep`: the
    /// action queries see latent tokens (MLMP = 0).
    pub fn prepare(&self, frame: &[f32], instruction: &str, mlmp_keep: bool) -> Result<Prepared> {
        let mut g = self.gpu.graph();
        let p = self.prepare_in(&mut g, frame, instruction, mlmp_keep, false)?;
        g.submit()?;
        Ok(p)
    }

    /// The MLMP = 1 policy sequence without latent slots: [cond | t × action queries]. With
    /// MLMP = 1 no action query sees a latent token (and nobody sees an action query), so the
    /// action outputs are those of the full sequence (moto-architecture.md §5.5 iii).
    pub fn prepare_actions_only(&self, frame: &[f32], instruction: &str) -> Result<Prepared> {
        if !self.cfg.act_pred {
            return Err(Error::input(
                "an actions-only pass needs a fine-tuned model",
            ));
        }
        let mut g = self.gpu.graph();
        let p = self.prepare_in(&mut g, frame, instruction, false, true)?;
        g.submit()?;
        Ok(p)
    }

    /// Records the condition tokens and mask into `g` (the caller submits), so a whole policy
    /// step is one submission. `actions_only`: the latent-free MLMP 1 layout.
    pub fn prepare_in(
        &self,
        g: &mut Graph,
        frame: &[f32],
        instruction: &str,
        mlmp_keep: bool,
        actions_only: bool,
    ) -> Result<Prepared> {
        if actions_only && !self.cfg.act_pred {
            return Err(Error::input(
                "an actions-only pass needs a fine-tuned model",
            ));
        }
        let s = self.image_size();
        if frame.len() != 3 * s * s {
            return Err(Error::input(format!(
                "frame has {} values; the model takes 3x{s}x{s}",
                frame.len()
            )));
        }
        let (ids, lang) = self.language(instruction)?;
        let mut lay = self.layout(ids.len());
        if actions_only {
            lay.n_lat = 0;
            lay.n_tok = lay.chunk;
            lay.n = lay.n_cond + lay.steps * lay.chunk;
        }
        let hsz = self.cfg.hidden_size;
        let p = self.cfg.mae.num_patches();
        let pixels = self.gpu.input_f32("frame", frame, &[1, 3, s, s])?;
        let keep = self
            .gpu
            .input_u32("lang_keep", &vec![1; ids.len()], &[ids.len()])?;
        let feats = self.model_vision.forward(g, &pixels)?; // (1+P, in): CLS, patches
        let raw = g.gpu.alloc(&[lay.n_cond, hsz], DType::F32)?;
        copy_box(
            g,
            &lang,
            &raw,
            &CopyBox {
                n: [1, 1, ids.len(), hsz],
                src_strides: [0, 0, hsz, 1],
                src_off: 0,
                dst_strides: [0, 0, hsz, 1],
                dst_off: 0,
            },
        )?;
        let patches = feats.rows_view(1, p)?;
        self.linear_rows(
            g,
            &self.embed_patch,
            &patches,
            &raw.offset_view(ids.len() * hsz, &[p, hsz]),
            p,
            Some(&self.embed_condition),
        )?;
        let cls = feats.rows_view(0, 1)?;
        self.linear_rows(
            g,
            &self.embed_img,
            &cls,
            &raw.offset_view((ids.len() + p) * hsz, &[1, hsz]),
            1,
            Some(&self.embed_condition),
        )?;
        let cond = self.embed_ln.forward(g, &raw)?;
        let mask = moto_mask(
            g,
            &MaskSpec {
                n: lay.n,
                lang: lay.lang,
                n_cond: lay.n_cond,
                n_tok: lay.n_tok,
                n_lat: lay.n_lat,
                finetuned: self.cfg.act_pred && self.cfg.latent_motion_pred,
                keep_latent: mlmp_keep,
            },
            &keep,
        )?;
        Ok(Prepared {
            layout: lay,
            cond,
            mask,
            lang_ids: ids,
            mlmp_keep,
        })
    }

    /// Stacked inputs rows [0, rows) of B sequences: LN'd condition tokens, latent queries,
    /// LN'd latent-code rows of `ids` ((B, t, 8) u32 on the GPU) and action queries.
    pub fn assemble(
        &self,
        g: &mut Graph,
        p: &Prepared,
        ids: &Tensor,
        batch: usize,
        rows: usize,
    ) -> Result<Tensor> {
        let lay = &p.layout;
        let hsz = self.cfg.hidden_size;
        let nl = if lay.n_lat == 0 {
            0
        } else {
            self.cfg.per_latent_motion_len
        };
        if nl > 0 && ids.numel() != batch * lay.steps * nl {
            return Err(Error::shape(format!(
                "assemble: {} ids for {batch} x {} steps x {nl}",
                ids.numel(),
                lay.steps
            )));
        }
        let x = g.gpu.alloc(&[batch * rows, hsz], DType::F32)?;
        let cond_rows = rows.min(lay.n_cond);
        let bx = |n: [usize; 4],
                  src_strides: [usize; 4],
                  src_off: usize,
                  dst_strides: [usize; 4],
                  dst_off: usize| CopyBox {
            n,
            src_strides,
            src_off,
            dst_strides,
            dst_off,
        };
        copy_box(
            g,
            &p.cond,
            &x,
            &bx(
                [1, batch, cond_rows, hsz],
                [0, 0, hsz, 1],
                0,
                [0, rows * hsz, hsz, 1],
                0,
            ),
        )?;
        let lat = if nl > 0 {
            Some(embed::gather(g, &self.ln_latent_table, ids)?)
        } else {
            None
        }; // (B·t·8, h)
        for s in 0..lay.steps {
            let base = lay.pos(s, 0);
            if base >= rows {
                break;
            }
            if let Some(lat) = &lat {
                copy_box(
                    g,
                    &self.ln_latent_query,
                    &x,
                    &bx(
                        [1, batch, 1, hsz],
                        [0, 0, 0, 1],
                        0,
                        [0, rows * hsz, hsz, 1],
                        base * hsz,
                    ),
                )?;
                let n_ids = (rows - base - 1).min(nl);
                if n_ids > 0 {
                    copy_box(
                        g,
                        lat,
                        &x,
                        &bx(
                            [1, batch, n_ids, hsz],
                            [0, lay.steps * nl * hsz, hsz, 1],
                            s * nl * hsz,
                            [0, rows * hsz, hsz, 1],
                            (base + 1) * hsz,
                        ),
                    )?;
                }
            }
            if let Some(aq) = &self.ln_action_queries {
                let start = base + lay.n_lat;
                if start < rows {
                    let n_aq = (rows - start).min(lay.chunk);
                    copy_box(
                        g,
                        aq,
                        &x,
                        &bx(
                            [1, batch, n_aq, hsz],
                            [0, 0, hsz, 1],
                            s * lay.chunk * hsz,
                            [0, rows * hsz, hsz, 1],
                            start * hsz,
                        ),
                    )?;
                }
            }
        }
        Ok(x)
    }

    /// Fresh QKV buffers for `batch` sequences of the layout.
    pub fn kv_state(&self, g: &Graph, p: &Prepared, batch: usize) -> Result<KvState> {
        let w = 3 * self.cfg.hidden_size;
        let qkv = (0..self.cfg.gpt.n_layer)
            .map(|_| g.gpu.alloc(&[batch * p.layout.n, w], DType::F32))
            .collect::<Result<_>>()?;
        Ok(KvState {
            qkv,
            batch,
            shared_prefix: 0,
        })
    }

    /// GPT over rows [start, start + r) of every sequence (x: (B·r, h)), reading keys and values
    /// of rows [0, start + r) from `kv`; returns ln_f(hidden) of the new rows (B·r, h).
    pub fn forward_rows(
        &self,
        g: &mut Graph,
        p: &Prepared,
        kv: &KvState,
        x: &Tensor,
        start: usize,
        r: usize,
    ) -> Result<Tensor> {
        self.forward_rows_keep(g, p, kv, x, start, r, r)
    }

    /// [`Self::forward_rows`] whose last layer computes only the last `keep` rows (one
    /// sequence): every row's keys and values still go into `kv`, but the rows nobody reads (a
    /// pass's condition tokens) skip that layer's attention, projection, LayerNorm and MLP.
    /// Returns ln_f(hidden) of rows [start + r − keep, start + r), (keep, h).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_rows_keep(
        &self,
        g: &mut Graph,
        p: &Prepared,
        kv: &KvState,
        x: &Tensor,
        start: usize,
        r: usize,
        keep: usize,
    ) -> Result<Tensor> {
        let hsz = self.cfg.hidden_size;
        let heads = self.cfg.gpt.n_head;
        let (n, b) = (p.layout.n, kv.batch);
        if start + r > n || x.numel() != b * r * hsz {
            return Err(Error::shape(format!(
                "forward rows {start}..{} of {n} with input {:?}",
                start + r,
                x.shape
            )));
        }
        if b > 1 && start < kv.shared_prefix {
            return Err(Error::shape(format!(
                "forward rows from {start}: rows below {} are shared by the {b} sequences",
                kv.shared_prefix
            )));
        }
        if keep == 0 || keep > r || (keep < r && b > 1) {
            return Err(Error::shape(format!(
                "forward rows keeping the last {keep} of {r} rows of {b} sequences"
            )));
        }
        let d = hsz / heads;
        let mut x = x.clone();
        let layers = self.h.len();
        for (i, (blk, qkv)) in self.h.iter().zip(&kv.qkv).enumerate() {
            let a = blk.ln_1.forward(g, &x)?;
            let w = &blk.c_attn.w;
            let rows = qkv.offset_view(start * 3 * hsz, &[r * b, 3 * hsz]);
            // One new row per sequence (decoding): the B rows are one matmul whose output rows
            // stride by a whole sequence, so the weight is read once rather than once per beam.
            let (m, batch, ldy) = if r == 1 {
                (b, 1, n * 3 * hsz)
            } else {
                (r, b, 3 * hsz)
            };
            matmul::record(
                g,
                &MatmulArgs {
                    x: &a,
                    w,
                    y: &rows,
                    m,
                    batch,
                    ldx: hsz,
                    ldy,
                    sx: r * hsz,
                    sb: 0,
                    sy: n * 3 * hsz,
                    ldr: 0,
                    sr: 0,
                    epi: Epilogue::default(),
                    variant: Variant::Auto,
                },
            )?;
            // The rows this layer computes past its keys and values: [q0, start + r).
            let nq = if i + 1 == layers { keep } else { r };
            let q0 = start + r - nq;
            let view = |off: usize| View {
                t: qkv,
                off,
                ld: 3 * hsz,
                bs: n * 3 * hsz,
            };
            let mask = p.mask.offset_view(q0 * n, &[nq, n]);
            let mut att = Attention::new(qkv, qkv, qkv, b, heads, 1.0 / (d as f32).sqrt());
            att.q = view(q0 * 3 * hsz);
            att.k = view(hsz);
            att.v = view(2 * hsz);
            att.nq = nq;
            att.nk = start + r;
            att.head_dim = d;
            att.causal = Some(q0 as i32);
            att.mask = Some(Mask::Keep {
                t: &mask,
                ld: n,
                bs: 0,
            });
            att.shared_keys = kv.shared_prefix;
            let ctx = attention::attention(g, &att)?.reshape(&[b * nq, hsz])?;
            let res = if nq == r { x } else { x.rows_view(r - nq, nq)? };
            let hid = blk.c_proj.forward(g, &ctx, None, Some(&res))?;
            let m = blk.ln_2.forward(g, &hid)?;
            let f = blk.c_fc.forward(g, &m, Some(self.act), None)?;
            x = blk.mlp_c_proj.forward(g, &f, None, Some(&hid))?;
        }
        self.ln_f.forward(g, &x)
    }

    /// Rows `slots` (positions within each sequence) of hidden (B·r rows, sequences of r rows),
    /// gathered into (B·len(slots), h).
    #[allow(clippy::too_many_arguments)]
    pub fn pick_rows(
        &self,
        g: &mut Graph,
        hidden: &Tensor,
        batch: usize,
        r: usize,
        first: usize,
        count: usize,
        step_stride: usize,
        steps: usize,
    ) -> Result<Tensor> {
        let hsz = self.cfg.hidden_size;
        let out = g.gpu.alloc(&[batch * steps * count, hsz], DType::F32)?;
        copy_box(
            g,
            hidden,
            &out,
            &CopyBox {
                n: [batch, steps, count, hsz],
                src_strides: [r * hsz, step_stride * hsz, hsz, 1],
                src_off: first * hsz,
                dst_strides: [steps * count * hsz, count * hsz, hsz, 1],
                dst_off: 0,
            },
        )?;
        Ok(out)
    }

    /// Latent logits (rows, C) from hidden rows.
    pub fn latent_logits(&self, g: &mut Graph, rows: &Tensor) -> Result<Tensor> {
        self.pred_latent_motion_head.forward(g, rows, None, None)
    }

    /// Action head on action-query hidden rows (rows, h) → (arm (rows, act_dim−1), gripper (rows, 1)).
    pub fn action_head(&self, g: &mut Graph, rows: &Tensor) -> Result<(Tensor, Tensor)> {
        let e = self.pred_act_mlps[0].forward(g, rows, None, None)?;
        let e = self.pred_act_mlps[1].forward(g, &e, None, None)?;
        Ok((
            self.pred_arm_act.forward(g, &e, None, None)?,
            self.pred_gripper_act.forward(g, &e, None, None)?,
        ))
    }

    /// Uploads (B, t, 8) ids, checking their range.
    pub fn upload_ids(&self, ids: &[u32]) -> Result<Tensor> {
        embed::check_ids(ids, self.cfg.codebook_size, "latent motion ids")?;
        self.gpu.input_u32("latent_ids", ids, &[ids.len()])
    }
}
