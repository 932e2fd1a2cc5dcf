// Shared by norm.wgsl and norm_sg.wgsl (prepended by the host after norm_f32.wgsl or
// norm_vec4.wgsl, which define the element type E and its horizontal sum): parameters, bindings
// and the per-invocation passes over a row (the kernels differ only in how they reduce).
// Offsets, strides and `n` count elements of E; `d` counts floats.

struct Params {
    rows: u32, d: u32, x_off: u32, y_off: u32,
    ldx: u32, ldy: u32, eps: f32, g_off: u32,
    b_off: u32, n: u32, rps: u32, _p2: u32, // rps: rows per subgroup (register-row kernel)
}

@group(0) @binding(0) var<storage, read> x: array<E>;
@group(0) @binding(1) var<storage, read> gamma: array<E>;
@group(0) @binding(2) var<storage, read> beta: array<E>;
@group(0) @binding(3) var<storage, read_write> y: array<E>;
// The params binding follows in each kernel (after any texture binding).

override RMS: bool = false;

// The row's elements first, first + stride, ...: one invocation's share of each pass.
fn partial_sum(xo: u32, first: u32, stride: u32) -> f32 {
    var s = E(0.0);
    for (var i = first; i < p.n; i += stride) { s += x[xo + i]; }
    return hsum(s);
}

fn partial_sq_dev(xo: u32, mean: f32, first: u32, stride: u32) -> f32 {
    var q = E(0.0);
    for (var i = first; i < p.n; i += stride) {
        let c = x[xo + i] - mean;
        q += c * c;
    }
    return hsum(q);
}

fn write_row(xo: u32, yo: u32, mean: f32, inv: f32, first: u32, stride: u32) {
    for (var i = first; i < p.n; i += stride) {
        var v = (x[xo + i] - mean) * inv * gamma[p.g_off + i];
        if (!RMS) { v += beta[p.b_off + i]; }
        y[yo + i] = v;
    }
}
