// Elementwise helpers.
// axpby: y[i] = alpha·a[i] + beta·b[i mod nb] (add, scale, broadcast-add of a row or table).
// copy4d: strided 4-D copy, out[o + Σ i_k·os_k] = in[s + Σ i_k·is_k] (slice, concat, permute).

struct AxpbyParams { n: u32, nb: u32, a_off: u32, b_off: u32, y_off: u32, alpha: f32, beta: f32, _p0: u32 }

@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> b: array<f32>;
@group(0) @binding(2) var<storage, read_write> y: array<f32>;
@group(0) @binding(3) var<uniform> p: AxpbyParams;

@compute @workgroup_size(256)
fn axpby(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 256u;
    if (i >= p.n) { return; }
    var v = p.alpha * a[p.a_off + i];
    if (p.beta != 0.0) { v = fma(p.beta, b[p.b_off + i % p.nb], v); }
    y[p.y_off + i] = v;
}
