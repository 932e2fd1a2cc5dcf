// The sum over a workgroup of WG invocations, by halving in workgroup memory; prepended by the
// host to the one-workgroup-per-row kernels (norm.wgsl, softmax.wgsl).

const WG: u32 = 64u;

var<workgroup> red: array<f32, WG>;

fn reduce_sum(v: f32, lid: u32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) { red[lid] += red[lid + s]; }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}
