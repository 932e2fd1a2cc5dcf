// VQ nearest code: for each row z of Z (M, D) and codebook E (C, D),
// d_j = (Σ z² + Σ e_j²) − 2·(z·e_j) in f32, in the official grouping; id = first argmin (ties →
// lowest index). Writes ids, optionally all distances (M, C), and the chosen rows E[id] (M, D).

struct Params { m: u32, d: u32, c: u32, z_off: u32, e_off: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> z: array<f32>;
@group(0) @binding(1) var<storage, read> e: array<f32>;
@group(0) @binding(2) var<storage, read_write> dist: array<f32>;
@group(0) @binding(3) var<storage, read_write> ids: array<u32>;
@group(0) @binding(4) var<storage, read_write> codes: array<f32>;
@group(0) @binding(5) var<uniform> p: Params;

override HAS_DIST: bool = false;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    if (i >= p.m) { return; }
    let zo = p.z_off + i * p.d;
    var zz = 0.0;
    for (var k = 0u; k < p.d; k++) { let v = z[zo + k]; zz = fma(v, v, zz); }
    var best = 3.4e38;
    var bi = 0u;
    for (var j = 0u; j < p.c; j++) {
        let eo = p.e_off + j * p.d;
        var ee = 0.0;
        var ze = 0.0;
        for (var k = 0u; k < p.d; k++) {
            let ev = e[eo + k];
            ee = fma(ev, ev, ee);
            ze = fma(z[zo + k], ev, ze);
        }
        let dj = (zz + ee) - 2.0 * ze;
        if (HAS_DIST) { dist[i * p.c + j] = dj; }
        if (dj < best) { best = dj; bi = j; }
    }
    ids[i] = bi;
    let bo = p.e_off + bi * p.d;
    for (var k = 0u; k < p.d; k++) { codes[i * p.d + k] = e[bo + k]; }
}
