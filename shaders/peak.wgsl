// Arithmetic peak probe for benchmarks: independent vec4 FMA chains in registers, no memory
// traffic but one store so the compiler keeps the work. FLOPs = 2·4·CHAINS·DEPTH·iters per
// invocation. Each chain takes DEPTH nested FMAs per write (the host generates the unrolled
// body at BODY for a few (CHAINS, DEPTH) and reports the fastest): llvmpipe turns every write
// of a loop variable into a masked store that costs about as much as an FMA, and how many
// chains its compiler keeps in registers, or packs two to a wider vector, differs by host. The
// factors differ per lane and component, so nothing is uniform or folded (one constant factor
// for all read about half the rate).

const CHAINS: u32 = /*@CHAINS*/;

struct Params { iters: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read_write> out: array<vec4<f32>>;
@group(0) @binding(1) var<uniform> p: Params;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let seed = f32(gid.x) * 1e-7;
    var a: array<vec4<f32>, CHAINS>;
    for (var c = 0u; c < CHAINS; c++) { a[c] = vec4<f32>(seed + f32(c) * 1e-3); }
    let m = vec4<f32>(0.999999 - seed * 1e-3, 0.999998, 0.999997 + seed, 0.999996);
    let k = vec4<f32>(seed, 1e-6, 2e-6, 3e-6 * seed);
    for (var i = 0u; i < p.iters; i++) {
        //@BODY
    }
    var s = vec4<f32>(0.0);
    for (var c = 0u; c < CHAINS; c++) { s += a[c]; }
    out[gid.x] = s;
}
