// Subgroup matmul: Y (M,N) = act(X (M,K) · B (K,N) + bias) + R, batched; same layout and
// parameters as matmul.wgsl. The SG lanes of a subgroup share TM = SG·RPL rows: each lane loads
// RPL rows of X (vec4 along K) and hands them to the others with subgroupBroadcast. Each lane
// owns GROUPS vec4 columns (1, 2, 4 or 8; the host generates their indices at @COLS), so every
// broadcast X row feeds 4·GROUPS FMAs per k and a lane issues RPL + 4·GROUPS loads per 4 k-steps
// for 16·TM·GROUPS FMAs. Two groups are columns c and c + SG; four are the lane's quad 4q..4q+3
// (one 16-column texture block per lane quad where weights are textures), eight 8q..8q+7.
// subgroupBroadcast needs a constant lane, so the host generates the unrolled body for the
// adapter's subgroup size (it must be fixed: min == max) at the @ACC, @BLOAD, @LOAD, @FMA and
// @STORE markers; constant indices everywhere keep the accumulators out of indexed memory.

const SG: u32 = /*@SG*/;   // subgroup size
const RPL: u32 = /*@RPL*/; // rows loaded per lane
const TM: u32 = SG * RPL;

@compute @workgroup_size(/*@WG*/)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let unit = wg.x * nsg + sgid; // this subgroup's SG·GROUPS vec4 columns
    //@COLS
    let row0 = wg.y * TM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let my_row = row0 + lane * RPL;
    let kp4 = (p.k + 3u) / 4u;
    //@ACC
    for (var k4 = 0u; k4 < kp4; k4++) {
        let bo = bb + k4 * 4u * p.np4;
        //@BLOAD
        //@LOAD
        //@FMA
    }
    //@STORE
}
