//! CPU references for every kernel, accumulating in f64. Slow and obviously correct: the GPU
//! kernels are tested against these on random inputs of awkward sizes.

use super::matmul::{Act, WeightLayout};

pub fn erf(x: f64) -> f64 {
    libm::erf(x)
}

pub fn activate(x: f64, act: Act) -> f64 {
    match act {
        Act::None => x,
        // 1 + erf(x/√2) as erfc(−x/√2): the same value, but without the cancellation that
        // leaves 1 + erf with no correct digit where erf is within 1e-16 of −1 (x < −8).
        Act::Gelu => 0.5 * x * libm::erfc(-x / std::f64::consts::SQRT_2),
        Act::GeluTanh => {
            0.5 * x
                * (1.0 + ((2.0 / std::f64::consts::PI).sqrt() * (x + 0.044715 * x * x * x)).tanh())
        }
        Act::Relu => x.max(0.0),
        Act::Tanh => x.tanh(),
    }
}

/// Y (M,N) = act(X (M,K)·W + b) + R with W in `layout`.
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    res: Option<&[f32]>,
    m: usize,
    k: usize,
    n: usize,
    layout: WeightLayout,
    act: Act,
) -> Vec<f32> {
    let mut y = vec![0f32; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0f64;
            for kk in 0..k {
                let wv = match layout {
                    WeightLayout::OutIn => w[j * k + kk],
                    WeightLayout::InOut => w[kk * n + j],
                };
                s += x[i * k + kk] as f64 * wv as f64;
            }
            if let Some(b) = bias {
                s += b[j] as f64;
            }
            let mut v = activate(s, act);
            if let Some(r) = res {
                v += r[i * n + j] as f64;
            }
            y[i * n + j] = v as f32;
        }
    }
    y
}

/// LayerNorm (beta = Some) or RMSNorm (beta = None) over rows of length d.
pub fn norm(x: &[f32], gamma: &[f32], beta: Option<&[f32]>, d: usize, eps: f64) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (row, out) in x.chunks(d).zip(y.chunks_mut(d)) {
        let mean = if beta.is_some() {
            row.iter().map(|&v| v as f64).sum::<f64>() / d as f64
        } else {
            0.0
        };
        let var = row.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / d as f64;
        let inv = 1.0 / (var + eps).sqrt();
        for i in 0..d {
            let mut v = (row[i] as f64 - mean) * inv * gamma[i] as f64;
            if let Some(b) = beta {
                v += b[i] as f64;
            }
            out[i] = v as f32;
        }
    }
    y
}

/// Row softmax (log = false) or log-softmax (log = true).
pub fn softmax(x: &[f32], n: usize, log: bool) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (row, out) in x.chunks(n).zip(y.chunks_mut(n)) {
        let m = row.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b as f64));
        let s: f64 = row.iter().map(|&v| (v as f64 - m).exp()).sum();
        for i in 0..n {
            out[i] = if log {
                (row[i] as f64 - m - s.ln()) as f32
            } else {
                ((row[i] as f64 - m).exp() / s) as f32
            };
        }
    }
    y
}

/// First index of the row maximum.
pub fn argmax(x: &[f32], n: usize) -> Vec<u32> {
    x.chunks(n)
        .map(|row| {
            let mut bi = 0;
            for (i, &v) in row.iter().enumerate() {
                if v > row[bi] {
                    bi = i;
                }
            }
            bi as u32
        })
        .collect()
}

/// What a query may see, for the attention reference.
pub struct AttnMasking<'a> {
    pub causal: Option<i64>,
    /// (Nq, Nk) additive values.
    pub additive: Option<&'a [f32]>,
    /// (Nq, Nk) keep flags.
    pub keep: Option<&'a [u32]>,
    /// (Nk) keep flags.
    pub key_keep: Option<&'a [u32]>,
    /// bias(h, i, j) added to the scores.
    pub bias: Option<&'a dyn Fn(usize, usize, usize) -> f32>,
}

/// O (Nq, H·d) for one batch element; Q (Nq, H·d), K, V (Nk, H·d).
#[allow(clippy::too_many_arguments)]
pub fn attention(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    nq: usize,
    nk: usize,
    heads: usize,
    d: usize,
    scale: f64,
    mk: &AttnMasking,
) -> Vec<f32> {
    let w = heads * d;
    let mut o = vec![0f32; nq * w];
    for h in 0..heads {
        for i in 0..nq {
            let mut scores: Vec<Option<f64>> = vec![None; nk];
            for (j, sc) in scores.iter_mut().enumerate() {
                if mk.causal.is_some_and(|off| j as i64 > i as i64 + off) {
                    continue;
                }
                if mk.keep.is_some_and(|m| m[i * nk + j] == 0)
                    || mk.key_keep.is_some_and(|m| m[j] == 0)
                {
                    continue;
                }
                let mut s = 0f64;
                for c in 0..d {
                    s += q[i * w + h * d + c] as f64 * k[j * w + h * d + c] as f64;
                }
                s *= scale;
                if let Some(a) = mk.additive {
                    s += a[i * nk + j] as f64;
                }
                if let Some(b) = mk.bias {
                    s += b(h, i, j) as f64;
                }
                if s.is_finite() {
                    *sc = Some(s);
                }
            }
            let m = scores
                .iter()
                .flatten()
                .fold(f64::NEG_INFINITY, |a, &b| a.max(b));
            let total: f64 = scores.iter().flatten().map(|s| (s - m).exp()).sum();
            for c in 0..d {
                let mut acc = 0f64;
                for (j, s) in scores.iter().enumerate() {
                    if let Some(s) = s {
                        acc += (s - m).exp() / total * v[j * w + h * d + c] as f64;
                    }
                }
                o[i * w + h * d + c] = if total > 0.0 { acc as f32 } else { 0.0 };
            }
        }
    }
    o
}

/// Nearest codes: (ids, distances (M, C)) with the official grouping (Σz² + Σe²) − 2·z·e.
pub fn vq(z: &[f32], e: &[f32], d: usize) -> (Vec<u32>, Vec<f32>) {
    let c = e.len() / d;
    let mut ids = Vec::new();
    let mut dist = Vec::new();
    for row in z.chunks(d) {
        let zz: f64 = row.iter().map(|&v| v as f64 * v as f64).sum();
        let mut best = (f64::INFINITY, 0);
        for j in 0..c {
            let ej = &e[j * d..][..d];
            let ee: f64 = ej.iter().map(|&v| v as f64 * v as f64).sum();
            let ze: f64 = row.iter().zip(ej).map(|(&a, &b)| a as f64 * b as f64).sum();
            let dj = (zz + ee) - 2.0 * ze;
            dist.push(dj as f32);
            if dj < best.0 {
                best = (dj, j);
            }
        }
        ids.push(best.1 as u32);
    }
    (ids, dist)
}

/// im2col of (B, C, H, W) into (B·gh·gw, C·P·P).
pub fn im2col(img: &[f32], b: usize, c: usize, h: usize, w: usize, p: usize) -> Vec<f32> {
    let (gh, gw) = (h / p, w / p);
    let mut out = Vec::with_capacity(b * gh * gw * c * p * p);
    for bi in 0..b {
        for ph in 0..gh {
            for pw in 0..gw {
                for ci in 0..c {
                    for kh in 0..p {
                        for kw in 0..p {
                            out.push(img[((bi * c + ci) * h + ph * p + kh) * w + pw * p + kw]);
                        }
                    }
                }
            }
        }
    }
    out
}

/// PixelShuffle(r) of tokens (B, gh·gw, C·r·r) into (B, C, gh·r, gw·r).
pub fn pixel_shuffle(y: &[f32], b: usize, c: usize, gh: usize, gw: usize, r: usize) -> Vec<f32> {
    let (h, w) = (gh * r, gw * r);
    let mut out = vec![0f32; b * c * h * w];
    for bi in 0..b {
        for ci in 0..c {
            for yy in 0..h {
                for xx in 0..w {
                    let tok = (yy / r) * gw + xx / r;
                    let ch = ci * r * r + (yy % r) * r + xx % r;
                    out[((bi * c + ci) * h + yy) * w + xx] =
                        y[(bi * gh * gw + tok) * c * r * r + ch];
                }
            }
        }
    }
    out
}

/// log(softmax(x)) in f32 as torch computes it (underflowing probabilities give −inf).
pub fn log_softmax_f32(x: &[f32]) -> Vec<f32> {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = x.iter().map(|v| (v - m).exp()).collect();
    let s: f32 = e.iter().sum();
    e.iter().map(|v| (v / s).ln()).collect()
}

/// The official `top_k_top_p_filtering` on one row of logits (already divided by the
/// temperature): removed values become −inf.
pub fn top_k_top_p_filter(logits: &mut [f32], top_k: usize, top_p: f32) {
    if top_k > 0 && top_k < logits.len() {
        let mut sorted = logits.to_vec();
        sorted.sort_by(|a, b| b.total_cmp(a));
        let kth = sorted[top_k - 1];
        logits
            .iter_mut()
            .filter(|v| **v < kth)
            .for_each(|v| *v = f32::NEG_INFINITY);
    }
    if top_p < 1.0 {
        let mut order: Vec<usize> = (0..logits.len()).collect();
        order.sort_by(|&a, &b| logits[b].total_cmp(&logits[a]).then(a.cmp(&b)));
        let sorted: Vec<f32> = order.iter().map(|&i| logits[i]).collect();
        let probs: Vec<f32> = log_softmax_f32(&sorted).iter().map(|v| v.exp()).collect();
        // Mass strictly before each sorted value (the official mask shifted right by one).
        let mut before = 0.0;
        for (r, &i) in order.iter().enumerate() {
            if r > 0 && before > top_p {
                logits[i] = f32::NEG_INFINITY;
            }
            before += probs[r];
        }
    }
}

/// Flat beam candidates: row b of `logits` (rows, C) as log_softmax + `scores[b]`.
pub fn beam_candidates(logits: &[f32], scores: &[f32], c: usize) -> Vec<f32> {
    logits
        .chunks(c)
        .zip(scores)
        .flat_map(|(row, &sc)| log_softmax_f32(row).into_iter().map(move |v| v + sc))
        .collect()
}

/// The `k` best flat candidates, best first, lowest index on ties (the official beam top-k).
pub fn top_candidates(cand: &[f32], k: usize) -> Vec<(usize, f32)> {
    let mut order: Vec<usize> = (0..cand.len()).collect();
    order.sort_by(|&a, &b| cand[b].total_cmp(&cand[a]).then(a.cmp(&b)));
    order.into_iter().take(k).map(|i| (i, cand[i])).collect()
}
