// Row-wise softmax, log-softmax and argmax-of-softmax, one workgroup per row.
// argmax returns the first index of the largest probability (torch.argmax on ties).

// The host prepends workgroup_sum.wgsl (WG, red, reduce_sum).

struct Params {
    rows: u32, n: u32, x_off: u32, y_off: u32,
    ldx: u32, ldy: u32, ids_off: u32, _p0: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;
@group(0) @binding(2) var<storage, read_write> ids: array<u32>;
@group(0) @binding(3) var<uniform> p: Params;

override MODE: u32 = 0u; // 0 softmax, 1 log-softmax, 2 argmax

var<workgroup> red_i: array<u32, WG>;

fn reduce_max(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] = max(red[lid], red[lid + s]); }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = wg.x + wg.y * 65535u;
    if (row >= p.rows) { return; }
    let lid = lid3.x;
    let xo = p.x_off + row * p.ldx;
    var m = -3.4e38;
    for (var i = lid; i < p.n; i += WG) { m = max(m, x[xo + i]); }
    m = reduce_max(m, lid);
    var s = 0.0;
    for (var i = lid; i < p.n; i += WG) { s += exp(x[xo + i] - m); }
    s = reduce_sum(s, lid);
    let yo = p.y_off + row * p.ldy;
    if (MODE == 0u) {
        let inv = 1.0 / s;
        for (var i = lid; i < p.n; i += WG) { y[yo + i] = exp(x[xo + i] - m) * inv; }
    } else if (MODE == 1u) {
        let ls = log(s);
        for (var i = lid; i < p.n; i += WG) { y[yo + i] = x[xo + i] - m - ls; }
    } else {
        let inv = 1.0 / s;
        var best = -1.0;
        var bi = 0xffffffffu;
        for (var i = lid; i < p.n; i += WG) {
            let pr = exp(x[xo + i] - m) * inv;
            if (pr > best) { best = pr; bi = i; }
        }
        red[lid] = best;
        red_i[lid] = bi;
        workgroupBarrier();
        for (var st = WG / 2u; st > 0u; st >>= 1u) {
            if (lid < st) {
                let ov = red[lid + st];
                let oi = red_i[lid + st];
                if (ov > red[lid] || (ov == red[lid] && oi < red_i[lid])) { red[lid] = ov; red_i[lid] = oi; }
            }
            workgroupBarrier();
        }
        if (lid == 0u) { ids[p.ids_off + row] = red_i[0]; }
    }
}
