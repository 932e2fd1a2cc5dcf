// Strided 4-D copy: out[o_off + Σ i_k·os_k] = src[s_off + Σ i_k·ss_k] over the index box
// n0 x n1 x n2 x n3 (slice, concat into a region, permute, transpose). Works on any 32-bit data.

struct Params {
    n0: u32, n1: u32, n2: u32, n3: u32,
    ss0: u32, ss1: u32, ss2: u32, ss3: u32,
    os0: u32, os1: u32, os2: u32, os3: u32,
    s_off: u32, o_off: u32, _p0: u32, _p1: u32,
}

@group(0) @binding(0) var<storage, read> src: array<u32>;
@group(0) @binding(1) var<storage, read_write> out: array<u32>;
@group(0) @binding(2) var<uniform> p: Params;

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 256u;
    let total = p.n0 * p.n1 * p.n2 * p.n3;
    if (i >= total) { return; }
    let i3 = i % p.n3;
    let r2 = i / p.n3;
    let i2 = r2 % p.n2;
    let r1 = r2 / p.n2;
    let i1 = r1 % p.n1;
    let i0 = r1 / p.n1;
    out[p.o_off + i0 * p.os0 + i1 * p.os1 + i2 * p.os2 + i3 * p.os3] =
        src[p.s_off + i0 * p.ss0 + i1 * p.ss1 + i2 * p.ss2 + i3 * p.ss3];
}
