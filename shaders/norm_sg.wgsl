// LayerNorm and RMSNorm, one row per subgroup: the lanes stride the row and reduce with
// subgroupAdd, so no workgroup barrier is needed (on lavapipe a barrier costs more than a row's
// arithmetic). Same parameters, bindings and two-pass statistics as norm.wgsl; used when the
// adapter has a fixed subgroup size (the host derives rows per workgroup from it and prepends
// norm_f32.wgsl or norm_vec4.wgsl, then norm_common.wgsl). Where vec4 rows fit, the host runs a
// variant that holds the row in registers instead of the three passes (ops/norm.rs,
// `source_sg_rows`).

@group(0) @binding(4) var<uniform> p: Params;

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
    if (!RMS) { mean = subgroupAdd(partial_sum(xo, lane, sg)) / df; }
    let inv = 1.0 / sqrt(subgroupAdd(partial_sq_dev(xo, mean, lane, sg)) / df + p.eps);
    write_row(xo, yo, mean, inv, lane, sg);
}
