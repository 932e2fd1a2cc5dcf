//! Antialiased bicubic resize, bit-exact with torch's CPU
//! `interpolate(mode='bicubic', antialias=True, align_corners=False)`: Keys kernel a = −0.5,
//! support scaled when downsampling, weights in f32 with fused multiply-adds and normalised by
//! their sequential f32 sum, width first then height, no clamping.

use crate::error::{Error, Result};

const A: f32 = -0.5;

fn keys(x: f32) -> f32 {
    let x = x.abs();
    if x < 1.0 {
        let t = (A + 2.0).mul_add(x, -(A + 3.0));
        (t * x).mul_add(x, 1.0)
    } else if x < 2.0 {
        let t = A.mul_add(x, -5.0 * A);
        let t = t.mul_add(x, 8.0 * A);
        t.mul_add(x, -4.0 * A)
    } else {
        0.0
    }
}

/// Per output index: first input index and normalised weights.
fn weights(n_in: usize, n_out: usize) -> Vec<(usize, Vec<f32>)> {
    let scale = n_in as f32 / n_out as f32;
    let (support, invscale) = if scale >= 1.0 {
        (2.0 * scale, 1.0 / scale)
    } else {
        (2.0, 1.0)
    };
    (0..n_out)
        .map(|i| {
            let center = scale * (i as f32 + 0.5);
            let xmin = ((center - support + 0.5).trunc() as i64).max(0) as usize;
            let xmax = ((center + support + 0.5).trunc() as i64)
                .min(n_in as i64)
                .max(xmin as i64) as usize;
            let mut w: Vec<f32> = (xmin..xmax)
                .map(|j| keys((j as f32 - center + 0.5) * invscale))
                .collect();
            let mut total = 0f32;
            for &v in &w {
                total += v;
            }
            if total != 0.0 {
                for v in &mut w {
                    *v /= total;
                }
            }
            (xmin, w)
        })
        .collect()
}

/// Resizes planar `src` (C, H, W) to (C, out_h, out_w).
pub fn resize_bicubic_aa(
    src: &[f32],
    c: usize,
    h: usize,
    w: usize,
    out_h: usize,
    out_w: usize,
) -> Result<Vec<f32>> {
    if src.len() != c * h * w || h == 0 || w == 0 || out_h == 0 || out_w == 0 {
        return Err(Error::shape(format!(
            "resize: {} values for {c}x{h}x{w} -> {out_h}x{out_w}",
            src.len()
        )));
    }
    let wx = weights(w, out_w);
    let wy = weights(h, out_h);
    let mut mid = vec![0f32; c * h * out_w];
    for ch in 0..c {
        for y in 0..h {
            let row = &src[(ch * h + y) * w..][..w];
            for (x, (x0, ws)) in wx.iter().enumerate() {
                let mut acc = row[*x0] * ws[0];
                for (j, &wj) in ws.iter().enumerate().skip(1) {
                    acc = row[x0 + j].mul_add(wj, acc);
                }
                mid[(ch * h + y) * out_w + x] = acc;
            }
        }
    }
    let mut out = vec![0f32; c * out_h * out_w];
    for ch in 0..c {
        for (y, (y0, ws)) in wy.iter().enumerate() {
            for x in 0..out_w {
                let at = |yy: usize| mid[(ch * h + yy) * out_w + x];
                let mut acc = at(*y0) * ws[0];
                for (j, &wj) in ws.iter().enumerate().skip(1) {
                    acc = at(y0 + j).mul_add(wj, acc);
                }
                out[(ch * out_h + y) * out_w + x] = acc;
            }
        }
    }
    Ok(out)
}

/// Model input from an RGB8 image (H, W, 3): /255, antialiased bicubic resize to size×size,
/// (x − mean)/std per channel; returns (3, size, size) planar f32 (policy path P1 of the spec).
pub fn preprocess_rgb8(
    rgb: &[u8],
    w: usize,
    h: usize,
    size: usize,
    mean: [f32; 3],
    std: [f32; 3],
) -> Result<Vec<f32>> {
    if rgb.len() != w * h * 3 {
        return Err(Error::input(format!(
            "image buffer has {} bytes, expected {w}x{h}x3",
            rgb.len()
        )));
    }
    let mut planar = vec![0f32; 3 * h * w];
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            planar[c * h * w + i] = px[c] as f32 / 255.0;
        }
    }
    let mut out = resize_bicubic_aa(&planar, 3, h, w, size, size)?;
    for c in 0..3 {
        for v in &mut out[c * size * size..(c + 1) * size * size] {
            *v = (*v - mean[c]) / std[c];
        }
    }
    Ok(out)
}
