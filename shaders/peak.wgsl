// Arithmetic peak probe for benchmarks: independent vec4 FMA chains in registers, no memory
// traffic but one store so the compiler keeps the work. FLOPs = 2·4·CHAINS·DEPTH·iters per
// invocation. Each chain takes DEPTH nested FMAs per write: llvmpipe turns every write of a loop
// variable into a masked store that costs about as much as an FMA (one FMA per write measured
// ~52 GFLOP/s on a 2-core host, four ~100, eight ~105).

const CHAINS: u32 = 8u; // DEPTH = 8 nested FMAs per chain write (the unrolled body)

struct Params { iters: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(1) var<uniform> p: Params;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let seed = f32(gid.x) * 1e-7;
    var a: array<vec4<f32>, CHAINS>;
    for (var c = 0u; c < CHAINS; c++) { a[c] = vec4<f32>(seed + f32(c) * 1e-3); }
    let m = vec4<f32>(0.999999);
    let k = vec4<f32>(1e-6);
    for (var i = 0u; i < p.iters; i++) {
        a[0] = fma(fma(fma(fma(fma(fma(fma(fma(a[0], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
        a[1] = fma(fma(fma(fma(fma(fma(fma(fma(a[1], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
        a[2] = fma(fma(fma(fma(fma(fma(fma(fma(a[2], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
        a[3] = fma(fma(fma(fma(fma(fma(fma(fma(a[3], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
        a[4] = fma(fma(fma(fma(fma(fma(fma(fma(a[4], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
        a[5] = fma(fma(fma(fma(fma(fma(fma(fma(a[5], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
        a[6] = fma(fma(fma(fma(fma(fma(fma(fma(a[6], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
        a[7] = fma(fma(fma(fma(fma(fma(fma(fma(a[7], m, k), m, k), m, k), m, k), m, k), m, k), m, k), m, k);
    }
    var s = vec4<f32>(0.0);
    for (var c = 0u; c < CHAINS; c++) { s += a[c]; }
    out[gid.x] = s;
}
