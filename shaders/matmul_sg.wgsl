// Subgroup matmul: Y (M,N) = act(X (M,K) · B (K,N) + bias) + R, batched; same layout and
// parameters as matmul.wgsl. The SG lanes of a subgroup own SG adjacent vec4 columns and the
// same TM = SG·RPL rows: each lane loads RPL rows of X (vec4 along K) and hands them to the
// others with subgroupBroadcast, so per 4 k-steps a lane issues RPL + 4 loads for 16·TM FMAs.
// subgroupBroadcast needs a constant lane, so the host generates the unrolled body for the
// adapter's subgroup size (it must be fixed: min == max) at the @LOAD, @FMA and @STORE markers;
// constant indices everywhere keep `acc` in registers.

const SG: u32 = 8u;  // subgroup size (host substitutes)
const RPL: u32 = 4u; // rows loaded per lane (host substitutes)
const TM: u32 = SG * RPL;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let col4 = (wg.x * nsg + sgid) * SG + lane;
    let row0 = wg.y * TM;
    let batch = wg.z;
    let c = min(col4, p.np4 - 1u);
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let my_row = row0 + lane * RPL;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    for (var k4 = 0u; k4 < kp4; k4++) {
        let bo = bb + k4 * 4u * p.np4 + c;
        let b0 = load_bk(bo, c, k4, 0u);
        let b1 = load_bk(bo + p.np4, c, k4, 1u);
        let b2 = load_bk(bo + 2u * p.np4, c, k4, 2u);
        let b3 = load_bk(bo + 3u * p.np4, c, k4, 3u);
        //@LOAD
        //@FMA
    }
    //@STORE
}
