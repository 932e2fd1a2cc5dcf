// LayerNorm and RMSNorm over the last dim, one workgroup per row, statistics in f32.
// LayerNorm: two passes (mean, then mean of squared deviations; never E[x²]−E[x]²),
// y = (x − mean)/sqrt(var + eps)·γ + β. RMSNorm (T5): y = x/sqrt(mean(x²) + eps)·γ.
// The host prepends norm_f32.wgsl or norm_vec4.wgsl (the element type), norm_common.wgsl
// (parameters, bindings, the passes over a row) and workgroup_sum.wgsl.

@group(0) @binding(4) var<uniform> p: Params;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid3: vec3<u32>) {
    let row = wg.x + wg.y * 65535u;
    if (row >= p.rows) { return; } // uniform per workgroup
    let lid = lid3.x;
    let xo = p.x_off + row * p.ldx;
    let yo = p.y_off + row * p.ldy;
    let df = f32(p.d);
    var mean = 0.0;
    if (!RMS) { mean = reduce_sum(partial_sum(xo, lid, WG), lid) / df; }
    let inv = 1.0 / sqrt(reduce_sum(partial_sq_dev(xo, mean, lid, WG), lid) / df + p.eps);
    write_row(xo, yo, mean, inv, lid, WG);
}
