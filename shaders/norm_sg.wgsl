// LayerNorm and RMSNorm, one row per subgroup: the lanes stride the row and reduce with
// subgroupAdd, so no workgroup barrier is needed (on lavapipe a barrier costs more than a row's
// arithmetic). Same parameters, bindings and two-pass statistics as norm.wgsl; used when the
// adapter has a fixed subgroup size (the host derives rows per workgroup from it).

const WG: u32 = 64u;

struct Params {
    rows: u32, d: u32, x_off: u32, y_off: u32,
    ldx: u32, ldy: u32, eps: f32, g_off: u32,
    b_off: u32, _p0: u32, _p1: u32, _p2: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> gamma: array<f32>;
@group(0) @binding(2) var<storage, read> beta: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

override RMS: bool = false;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_size) sg: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let row = (wg.x + wg.y * 65535u) * nsg + sgid;
    if (row >= p.rows) { return; } // uniform per subgroup
    let xo = p.x_off + row * p.ldx;
    let yo = p.y_off + row * p.ldy;
    let df = f32(p.d);
    var mean = 0.0;
    if (!RMS) {
        var s = 0.0;
        for (var i = lane; i < p.d; i += sg) { s += x[xo + i]; }
        mean = subgroupAdd(s) / df;
    }
    var q = 0.0;
    for (var i = lane; i < p.d; i += sg) {
        let c = x[xo + i] - mean;
        q += c * c;
    }
    let inv = 1.0 / sqrt(subgroupAdd(q) / df + p.eps);
    for (var i = lane; i < p.d; i += sg) {
        var v = (x[xo + i] - mean) * inv * gamma[p.g_off + i];
        if (!RMS) { v += beta[p.b_off + i]; }
        y[yo + i] = v;
    }
}
