//! Candidate selection for beam search and sampling on the GPU (one workgroup per position),
//! so a whole latent step records into one submission and only the final ids come back.

use super::u32_of;
use super::uniform::Uniform;
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

pub const SOURCE: &str = include_str!("../../shaders/beam.wgsl");

crate::uniform! {
    /// beam.wgsl's `Params`.
    pub struct BeamParams {
        pub rows: u32, pub c: u32, pub k: u32, pub pos: u32,
        pub hist_len: u32, pub top_k: u32, pub seed_lo: u32, pub seed_hi: u32,
        pub stream: u32, pub inv_temp: f32, pub top_p: f32, pub _p0: u32,
    }
}
const KERNEL: KernelDesc = KernelDesc {
    name: "beam",
    source: SOURCE,
    entry: "main",
    bindings: &[
        BindKind::Read,
        BindKind::Read,
        BindKind::Read,
        BindKind::ReadWrite,
        BindKind::ReadWrite,
        BindKind::ReadWrite,
        BindKind::ReadWrite,
        BindKind::ReadWrite,
    ],
};

/// Largest K the kernel keeps in workgroup memory (MAX_K in beam.wgsl).
pub const MAX_BEAMS: usize = 256;

/// How candidates are picked.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pick {
    /// The K best log-probability sums (ties → lowest flat index).
    Best,
    /// K draws without replacement ∝ exp(score) after temperature and the official top-k /
    /// top-p filter (top_k 0 and top_p 1 switch them off). `stream` separates the draws of
    /// different positions under one seed.
    Sample {
        temperature: f32,
        top_k: usize,
        top_p: f32,
        seed: u64,
        stream: u32,
    },
}

/// The K new beams, sorted by score (best first).
pub struct Beams {
    /// (K) f32 summed log probabilities.
    pub scores: Tensor,
    /// (K, hist_len) u32 id histories.
    pub hist: Tensor,
    /// (K) u32 token chosen at this position, and (K) u32 the beam it extends.
    pub tok: Tensor,
    pub parent: Tensor,
}

/// Picks `k` beams from `logits` (rows, C) extending beams with `scores` (rows) and id
/// histories `hist` (rows, hist_len); the token goes to history slot `pos`.
pub fn select(
    g: &mut Graph,
    logits: &Tensor,
    scores: &Tensor,
    hist: &Tensor,
    pos: usize,
    k: usize,
    pick: Pick,
) -> Result<Beams> {
    let (rows, c) = (logits.rows(), logits.cols());
    let hist_len = hist.cols();
    if scores.numel() != rows || hist.rows() != rows || hist.dtype != DType::U32 || pos >= hist_len
    {
        return Err(Error::shape(format!(
            "beam select: logits {:?}, scores {:?}, hist {:?}, slot {pos}",
            logits.shape, scores.shape, hist.shape
        )));
    }
    for t in [logits, scores, hist] {
        if t.offset != 0 {
            return Err(Error::shape("beam select reads whole tensors (offset 0)"));
        }
    }
    if k == 0 || k > MAX_BEAMS || k > rows * c {
        return Err(Error::input(format!(
            "beam size {k} must be in 1..={}",
            MAX_BEAMS.min(rows * c)
        )));
    }
    let (sample, inv_temp, top_k, top_p, seed, stream) = match pick {
        Pick::Best => (false, 1.0, 0, 1.0, 0, 0),
        Pick::Sample {
            temperature,
            top_k,
            top_p,
            seed,
            stream,
        } => {
            // Written to refuse NaN too.
            if temperature.is_nan()
                || temperature <= 0.0
                || top_p.is_nan()
                || top_p <= 0.0
                || top_p > 1.0
            {
                return Err(Error::input("temperature must be > 0 and top-p in (0, 1]"));
            }
            (true, 1.0 / temperature, top_k.min(c), top_p, seed, stream)
        }
    };
    let cand = g.gpu.alloc(&[2 * rows * c], DType::F32)?;
    let out = Beams {
        scores: g.gpu.alloc(&[k], DType::F32)?,
        hist: g.gpu.alloc(&[k, hist_len], DType::U32)?,
        tok: g.gpu.alloc(&[k], DType::U32)?,
        parent: g.gpu.alloc(&[k], DType::U32)?,
    };
    let words = BeamParams {
        rows: u32_of(rows, "beams")?,
        c: u32_of(c, "codebook")?,
        k: k as u32,
        pos: pos as u32,
        hist_len: u32_of(hist_len, "history")?,
        top_k: top_k as u32,
        seed_lo: seed as u32,
        seed_hi: (seed >> 32) as u32,
        stream,
        inv_temp,
        top_p,
        ..Default::default()
    };
    let binds = [
        Binding::T(logits),
        Binding::T(scores),
        Binding::T(hist),
        Binding::T(&cand),
        Binding::T(&out.scores),
        Binding::T(&out.hist),
        Binding::T(&out.tok),
        Binding::T(&out.parent),
    ];
    g.dispatch(
        &KERNEL,
        &[("SAMPLE", sample as u32 as f64)],
        &binds,
        &words.bytes(),
        [1, 1, 1],
    )?;
    Ok(out)
}
