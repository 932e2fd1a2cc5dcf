//! Video imitation: a demo's motion tokens applied step by step to a new first frame, each
//! decoded frame fed back (normalized, unclamped) as the next condition frame.

use crate::error::{Error, Result};
use crate::models::tokenizer::{Encoded, LatentMotionTokenizer};

/// The demo's encoding (with its intermediate tensors when `dump`) and the frames decoded from
/// `first`, one per demo pair; `on_frame` is told how many are done.
pub fn imitate(
    tok: &LatentMotionTokenizer,
    demo: &[Vec<f32>],
    first: &[f32],
    dump: bool,
    mut on_frame: impl FnMut(usize),
) -> Result<(Encoded, Vec<Vec<f32>>)> {
    if demo.len() < 2 {
        return Err(Error::input(format!(
            "the demo needs at least two frames, got {}",
            demo.len()
        )));
    }
    let enc = tok.encode(demo, dump)?;
    let mut cur = first.to_vec();
    let mut out = Vec::with_capacity(enc.ids.len());
    for (k, ids) in enc.ids.iter().enumerate() {
        cur = tok.decode(&[cur], std::slice::from_ref(ids))?.remove(0);
        out.push(cur.clone());
        on_frame(k + 1);
    }
    Ok((enc, out))
}
