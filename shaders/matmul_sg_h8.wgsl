// Subgroup matmul for f16 weights, 8 columns per lane: each lane owns the adjacent vec4 columns
// 2q and 2q + 1 and fetches both with one 16-byte load (8 halves) per k row, so per 4 k-steps a
// lane issues RPL + 4 loads for 32·TM FMAs (matmul_sg2 with f16 weights needs RPL + 8). The
// host prepends matmul_common.wgsl with B declared as array<vec4<u32>> and the lo / hi unpack
// helpers (needs Np % 8 == 0 and a 16-byte aligned weight offset) and generates the unrolled
// body as for matmul_sg.wgsl with two column groups. Where the weight is a texture (CPU
// adapters), the host binds it as `bt` and swaps the body of `wload` (TEX_LOAD), as for
// matmul_sg_h16.wgsl.

// Weight word (8 halves) of lane pair qc in k row 4·k4 + j; bo = that pair's word in row 4·k4.
fn wload(bo: u32, np8: u32, qc: u32, k4: u32, j: u32) -> vec4<u32> {
    return /*@W_LOAD*/;
}

const SG: u32 = /*@SG*/;   // subgroup size
const RPL: u32 = /*@RPL*/; // rows loaded per lane
const TM: u32 = SG * RPL;

@compute @workgroup_size(/*@WG*/) // a multiple of SG
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let q = (wg.x * nsg + sgid) * SG + lane; // column pair: vec4 columns 2q, 2q + 1
    let col4 = 2u * q;
    let col4b = col4 + 1u;
    let np8 = p.np4 / 2u;
    let qc = min(q, np8 - 1u);
    let row0 = wg.y * TM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let bb = (p.b_off + batch * p.sb) / 2u;
    let my_row = row0 + lane * RPL;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    var acc2: array<vec4<f32>, TM>;
    for (var k4 = 0u; k4 < kp4; k4++) {
        let bo = bb + k4 * 4u * np8 + qc;
        let w0 = wload(bo, np8, qc, k4, 0u);
        let w1 = wload(bo, np8, qc, k4, 1u);
        let w2 = wload(bo, np8, qc, k4, 2u);
        let w3 = wload(bo, np8, qc, k4, 3u);
        let b0 = lo(w0); let e0 = hi(w0);
        let b1 = lo(w1); let e1 = hi(w1);
        let b2 = lo(w2); let e2 = hi(w2);
        let b3 = lo(w3); let e3 = hi(w3);
        //@LOAD
        //@FMA
    }
    //@STORE
}
