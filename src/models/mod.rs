//! Models: the frozen ViT-MAE encoder, M-Former, VQ, the LMT decoder (together the
//! [`tokenizer::LatentMotionTokenizer`]), T5 and Moto-GPT. Struct fields mirror checkpoint names.

pub mod decoder;
pub mod m_former;
pub mod mae;
pub mod moto_gpt;
pub mod t5;
pub mod text;
pub mod tokenizer;

use crate::error::Result;
use crate::gpu::{Graph, Tensor};
use crate::ops::elementwise::{copy_box, CopyBox};

/// Copies `src` rows (n per batch, batch stride `src_bs`, 0 = broadcast) into rows
/// `at..at+n` of every sequence of `dst` (B sequences of `seq` rows of width `w`).
#[allow(clippy::too_many_arguments)]
pub(crate) fn place_rows(
    g: &mut Graph,
    src: &Tensor,
    src_off: usize,
    src_bs: usize,
    dst: &Tensor,
    batch: usize,
    seq: usize,
    at: usize,
    n: usize,
    w: usize,
) -> Result<()> {
    copy_box(
        g,
        src,
        dst,
        &CopyBox {
            n: [1, batch, n, w],
            src_strides: [0, src_bs, w, 1],
            src_off,
            dst_strides: [0, seq * w, w, 1],
            dst_off: at * w,
        },
    )
}
