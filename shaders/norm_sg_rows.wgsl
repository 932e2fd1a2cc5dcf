// LayerNorm and RMSNorm, one row per subgroup, the lane's part of the row held in registers:
// chunks lane, lane + SG, … are loaded once and both statistics and the output come from
// there. norm_sg.wgsl reads the row three times instead; on lavapipe every storage-buffer load
// is a per-lane, per-word bounds-checked loop, so loads set a norm's cost. Same parameters,
// bindings and sums (in the same order: the same bits) as norm_sg.wgsl with vec4 elements. The
// host generates the body at @BODY, unrolled over the ceil(n / SG) chunks per lane for the
// adapter's fixed subgroup size (named values: lavapipe would index a local array per lane,
// through memory), and prepends norm_vec4.wgsl and norm_common.wgsl.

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
    //@BODY
}
