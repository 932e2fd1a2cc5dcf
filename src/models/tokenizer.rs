//! The Latent Motion Tokenizer: (frame_t, frame_t+Δ) → `query_num` motion token ids, and
//! (frame_t, ids) → predicted frame_t+Δ. Frames are normalized (3, S, S) f32 (see
//! [`crate::image::RgbImage::preprocess`]).

use super::decoder::Decoder;
use super::m_former::MFormer;
use super::mae::Mae;
use crate::checkpoint::load_converted;
use crate::config::{Converted, Model, TokenizerConfig};
use crate::error::{Error, Result};
use crate::gpu::{Gpu, Tensor};
use crate::nn::{Linear, Weights};
use crate::ops::embed;
use crate::ops::matmul::{Act, WeightLayout};
use crate::ops::vq;
use std::path::Path;
use std::sync::Arc;

pub struct LatentMotionTokenizer {
    pub gpu: Arc<Gpu>,
    pub cfg: TokenizerConfig,
    pub image_encoder: Mae,
    pub m_former: MFormer,
    pub vq_down_0: Linear,
    pub vq_down_2: Linear,
    /// vector_quantizer.embedding.weight (C, D).
    pub codebook: Tensor,
    pub decoder: Decoder,
}

/// Intermediate tensors of one tokenize call (host copies, row-major), for `--dump`.
#[derive(Debug, Default)]
pub struct EncodeDump {
    /// (F, 3, S, S) model inputs.
    pub pixels: Vec<f32>,
    /// (F, 1+P, mae hidden).
    pub mae: Vec<f32>,
    /// (B, seq, hidden) M-Former final LayerNorm output.
    pub m_former: Vec<f32>,
    /// (B, q, hidden) pre-VQ motion features.
    pub queries: Vec<f32>,
    /// (B, q, codebook_dim) vq_down output.
    pub vq_down: Vec<f32>,
    /// (B, q, C) squared distances to every code.
    pub distances: Vec<f32>,
}

/// What an encode reads back besides the ids.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Reads {
    Ids,
    /// The pre-VQ motion features (`EncodeDump::queries` alone).
    Features,
    /// Every intermediate tensor (`--dump`).
    Dump,
}

pub struct Encoded {
    /// One row of `query_num` ids per consecutive pair.
    pub ids: Vec<Vec<u8>>,
    pub dump: Option<EncodeDump>,
}

impl LatentMotionTokenizer {
    pub fn load(gpu: &Arc<Gpu>, dir: &Path) -> Result<Self> {
        let (conv, tensors) = load_converted(dir)?;
        if !matches!(conv.model, Model::LatentMotionTokenizer(_)) {
            return Err(Error::file(
                dir,
                format!(
                    "this is a {} folder, not a latent motion tokenizer",
                    conv.model.kind()
                ),
            ));
        }
        Self::from_weights(gpu, &conv, tensors)
    }

    /// Builds the model from a config and checked host tensors (e.g. random weights).
    pub fn from_weights(
        gpu: &Arc<Gpu>,
        conv: &Converted,
        tensors: crate::checkpoint::TensorMap,
    ) -> Result<Self> {
        let cfg = match &conv.model {
            Model::LatentMotionTokenizer(c) => c.clone(),
            m => {
                return Err(Error::input(format!(
                    "a {} config is not a latent motion tokenizer",
                    m.kind()
                )))
            }
        };
        let w = Weights::for_model(tensors, conv, gpu);
        Ok(LatentMotionTokenizer {
            image_encoder: Mae::load(gpu, &w, &conv.mae_prefix, &cfg.mae)?,
            m_former: MFormer::load(gpu, &w, &cfg.m_former)?,
            vq_down_0: Linear::load(gpu, &w, "vq_down_resampler.0", WeightLayout::OutIn)?,
            vq_down_2: Linear::load(gpu, &w, "vq_down_resampler.2", WeightLayout::OutIn)?,
            codebook: w.upload(gpu, "vector_quantizer.embedding.weight")?,
            decoder: Decoder::load(gpu, &w, &cfg.decoder)?,
            gpu: gpu.clone(),
            cfg,
        })
    }

    /// Tokenizes and decodes blank frames once so every pipeline is compiled before real work.
    pub fn warm_up(&self) -> Result<()> {
        let blank = vec![0.0; self.frame_len()];
        let ids = self.tokenize(&[blank.clone(), blank.clone()])?;
        self.decode(&[blank], &ids).map(drop)
    }

    pub fn image_size(&self) -> usize {
        self.cfg.mae.image_size
    }

    fn frame_len(&self) -> usize {
        3 * self.image_size() * self.image_size()
    }

    fn upload_frames(&self, frames: &[&[f32]]) -> Result<Tensor> {
        let n = self.frame_len();
        if let Some((i, f)) = frames.iter().enumerate().find(|(_, f)| f.len() != n) {
            return Err(Error::input(format!(
                "frame {i} has {} values; the model takes 3x{s}x{s} = {n}",
                f.len(),
                s = self.image_size()
            )));
        }
        let flat: Vec<f32> = frames.iter().flat_map(|f| f.iter().copied()).collect();
        let s = self.image_size();
        self.gpu
            .input_f32("frames", &flat, &[frames.len(), 3, s, s])
    }

    /// Frames per submission: bounded so every intermediate fits one storage binding.
    fn window(&self) -> usize {
        let m = &self.cfg.mae;
        let t = m.num_patches() + 1;
        let widest = (3 * m.vit.hidden)
            .max(m.vit.intermediate)
            .max(3 * self.cfg.m_former.vit.hidden)
            .max(self.cfg.m_former.vit.intermediate);
        let per_frame = (t * widest * 4) as u64 * 2;
        ((self.gpu.max_binding() / per_frame.max(1)) as usize).clamp(2, 16)
    }

    /// Tokenizes consecutive pairs of `frames` (F ≥ 2 → F − 1 rows of ids). Every frame goes
    /// through the MAE once; long inputs run in windows that share their boundary frame.
    pub fn encode(&self, frames: &[Vec<f32>], dump: bool) -> Result<Encoded> {
        self.encode_with_progress(frames, dump, &mut |_, _| {})
    }

    /// [`Self::encode`], calling `progress(pairs done, pairs total)` after every window.
    pub fn encode_with_progress(
        &self,
        frames: &[Vec<f32>],
        dump: bool,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Encoded> {
        self.encode_reading(
            frames,
            if dump { Reads::Dump } else { Reads::Ids },
            progress,
        )
    }

    fn encode_reading(
        &self,
        frames: &[Vec<f32>],
        reads: Reads,
        progress: &mut dyn FnMut(usize, usize),
    ) -> Result<Encoded> {
        let dump = reads != Reads::Ids;
        if frames.len() < 2 {
            return Err(Error::input(format!(
                "tokenizing needs at least two frames, got {}",
                frames.len()
            )));
        }
        let win = self.window();
        let mut ids = Vec::with_capacity(frames.len() - 1);
        let mut d = dump.then(EncodeDump::default);
        let mut start = 0;
        while start + 1 < frames.len() {
            let end = (start + win).min(frames.len());
            let chunk: Vec<&[f32]> = frames[start..end].iter().map(Vec::as_slice).collect();
            let (chunk_ids, chunk_dump) = self.encode_window(&chunk, reads, start > 0)?;
            ids.extend(chunk_ids);
            if let (Some(d), Some(c)) = (d.as_mut(), chunk_dump) {
                d.pixels.extend(c.pixels);
                d.mae.extend(c.mae);
                d.m_former.extend(c.m_former);
                d.queries.extend(c.queries);
                d.vq_down.extend(c.vq_down);
                d.distances.extend(c.distances);
            }
            start = end - 1;
            progress(ids.len(), frames.len() - 1);
        }
        Ok(Encoded { ids, dump: d })
    }

    fn encode_window(
        &self,
        frames: &[&[f32]],
        reads: Reads,
        skip_first: bool,
    ) -> Result<(Vec<Vec<u8>>, Option<EncodeDump>)> {
        let f = frames.len();
        let q = self.cfg.m_former.query_num;
        let dump = reads == Reads::Dump;
        let pixels = self.upload_frames(frames)?;
        let mut g = self.gpu.graph();
        let mae = self.image_encoder.forward(&mut g, &pixels)?;
        let mf = self.m_former.forward(&mut g, &mae, f, dump)?;
        let zd = self
            .vq_down_0
            .forward(&mut g, &mf.queries, Some(Act::Tanh), None)?;
        let zd = self.vq_down_2.forward(&mut g, &zd, None, None)?;
        let v = vq::nearest(&mut g, &zd, &self.codebook, dump)?;
        let h_ids = g.read(&v.ids);
        let h_queries = (reads == Reads::Features).then(|| g.read(&mf.queries));
        let handles = dump.then(|| {
            [
                g.read(&pixels),
                g.read(&mae),
                g.read(mf.last_hidden_state.as_ref().unwrap_or(&mf.queries)),
                g.read(&mf.queries),
                g.read(&zd),
                g.read(v.dist.as_ref().unwrap_or(&v.ids)),
            ]
        });
        let out = g.submit()?;
        let raw = out.u32(h_ids);
        let ids = raw
            .chunks(q)
            .map(|c| c.iter().map(|&i| i as u8).collect())
            .collect();
        if let Some(h) = h_queries {
            return Ok((
                ids,
                Some(EncodeDump {
                    queries: out.f32(h),
                    ..Default::default()
                }),
            ));
        }
        let dump = handles.map(|h| {
            // A window after the first repeats its first frame: keep each frame once.
            let (px, mae_rows) = (
                self.frame_len(),
                (self.cfg.mae.num_patches() + 1) * self.cfg.mae.vit.hidden,
            );
            let skip = |v: Vec<f32>, n: usize| if skip_first { v[n..].to_vec() } else { v };
            EncodeDump {
                pixels: skip(out.f32(h[0]), px),
                mae: skip(out.f32(h[1]), mae_rows),
                m_former: out.f32(h[2]),
                queries: out.f32(h[3]),
                vq_down: out.f32(h[4]),
                distances: out.f32(h[5]),
            }
        });
        Ok((ids, dump))
    }

    /// Motion token ids of every consecutive pair.
    pub fn tokenize(&self, frames: &[Vec<f32>]) -> Result<Vec<Vec<u8>>> {
        Ok(self.encode(frames, false)?.ids)
    }

    /// Pre-VQ motion features (F − 1, query_num, hidden), for users who want embeddings (only
    /// these come back; the M-Former's last layer runs its query slots alone).
    pub fn motion_features(&self, frames: &[Vec<f32>]) -> Result<Vec<f32>> {
        Ok(self
            .encode_reading(frames, Reads::Features, &mut |_, _| {})?
            .dump
            .map(|d| d.queries)
            .unwrap_or_default())
    }

    /// Predicted next frames (normalized, unclamped) for each (condition frame, ids) pair.
    pub fn decode(&self, cond: &[Vec<f32>], ids: &[Vec<u8>]) -> Result<Vec<Vec<f32>>> {
        if cond.len() != ids.len() || cond.is_empty() {
            return Err(Error::input(format!(
                "decode needs one id row per frame, got {} frames and {} rows",
                cond.len(),
                ids.len()
            )));
        }
        let q = self.cfg.decoder.query_num;
        let mut flat = Vec::with_capacity(ids.len() * q);
        for (i, row) in ids.iter().enumerate() {
            if row.len() != q {
                return Err(Error::input(format!(
                    "id row {i} has {} ids; the decoder takes {q}",
                    row.len()
                )));
            }
            flat.extend(row.iter().map(|&v| v as u32));
        }
        embed::check_ids(&flat, self.cfg.codebook_size, "motion token ids")?;
        let mut out = Vec::with_capacity(cond.len());
        for (cc, ic) in cond
            .chunks(self.window())
            .zip(flat.chunks(self.window() * q))
        {
            let frames: Vec<&[f32]> = cc.iter().map(Vec::as_slice).collect();
            let pixels = self.upload_frames(&frames)?;
            let idt = self.gpu.input_u32("ids", ic, &[ic.len()])?;
            let mut g = self.gpu.graph();
            let codes = embed::gather(&mut g, &self.codebook, &idt)?;
            let img = self.decoder.forward(&mut g, &pixels, &codes)?;
            let h = g.read(&img);
            let v = g.submit()?.f32(h);
            out.extend(v.chunks(self.frame_len()).map(<[f32]>::to_vec));
        }
        Ok(out)
    }
}
