//! The Moto-GPT attention mask as a kernel (see shaders/moto_mask.wgsl), so no N×N mask is
//! uploaded per call.

use super::elementwise::flat_groups;
use super::uniform::Uniform;
use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Graph, KernelDesc, Tensor};

crate::uniform! {
    /// moto_mask.wgsl's `Params`.
    pub struct MaskParams {
        pub n: u32, pub l: u32, pub n_cond: u32, pub n_tok: u32,
        pub n_lat: u32, pub finetuned: u32, pub keep_latent: u32, pub lang_off: u32,
    }
}

pub const SOURCE: &str = include_str!("../../shaders/moto_mask.wgsl");
const KERNEL: KernelDesc = KernelDesc {
    name: "moto_mask",
    source: SOURCE,
    entry: "main",
    bindings: &[BindKind::Read, BindKind::ReadWrite],
};

/// Sequence layout of one Moto-GPT input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MaskSpec {
    pub n: usize,
    pub lang: usize,
    pub n_cond: usize,
    pub n_tok: usize,
    /// Latent query + latent tokens per step.
    pub n_lat: usize,
    pub finetuned: bool,
    /// Action queries see latent tokens (MLMP = 0).
    pub keep_latent: bool,
}

/// (N, N) u32 keep-mask; `lang_keep` (L) u32 marks real (1) and padded (0) language tokens.
pub fn moto_mask(g: &mut Graph, spec: &MaskSpec, lang_keep: &Tensor) -> Result<Tensor> {
    if lang_keep.numel() < spec.lang || spec.n_tok == 0 || spec.n < spec.n_cond {
        return Err(Error::shape(format!("moto mask: bad layout {spec:?}")));
    }
    let out = g.gpu.alloc(&[spec.n, spec.n], DType::U32)?;
    let words = MaskParams {
        n: spec.n as u32,
        l: spec.lang as u32,
        n_cond: spec.n_cond as u32,
        n_tok: spec.n_tok as u32,
        n_lat: spec.n_lat as u32,
        finetuned: spec.finetuned as u32,
        keep_latent: spec.keep_latent as u32,
        lang_off: lang_keep.offset as u32,
    };
    g.dispatch(
        &KERNEL,
        &[],
        &[Binding::T(lang_keep), Binding::T(&out)],
        &words.bytes(),
        flat_groups(spec.n * spec.n),
    )?;
    Ok(out)
}
