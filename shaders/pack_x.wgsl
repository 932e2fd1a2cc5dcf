// Copies a matmul's X (M rows of K values, row stride ldx, from element x_off) into the
// scratch texture xt, texel (k4, row) = X[row, 4·k4 .. 4·k4 + 3] as f32 bits, zero past K: the
// subgroup matmuls on CPU adapters then load X rows as texels (see gpu/scratch.rs).

struct Params { m: u32, k: u32, kp4: u32, ldx: u32, x_off: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>; // same buffer as x (vec4 loads)
@group(0) @binding(2) var xt: texture_storage_2d<rgba32uint, write>;
@group(0) @binding(3) var<uniform> p: Params;

override XVEC: bool = false; // rows start 16-byte aligned and K % 4 == 0

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) id: vec3<u32>) {
    let k4 = id.x;
    let row = id.y;
    if (k4 >= p.kp4 || row >= p.m) {
        return;
    }
    let o = p.x_off + row * p.ldx;
    var v = vec4<f32>(0.0);
    if (XVEC) {
        v = x4[o / 4u + k4];
    } else {
        let k = 4u * k4;
        if (k < p.k) { v.x = x[o + k]; }
        if (k + 1u < p.k) { v.y = x[o + k + 1u]; }
        if (k + 2u < p.k) { v.z = x[o + k + 2u]; }
        if (k + 3u < p.k) { v.w = x[o + k + 3u]; }
    }
    textureStore(xt, vec2<u32>(k4, row), bitcast<vec4<u32>>(v));
}
