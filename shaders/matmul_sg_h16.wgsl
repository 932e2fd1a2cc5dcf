// Subgroup matmul for f16 weights, 16 columns per lane: like matmul_sg_h8.wgsl, but each lane
// owns vec4 columns 4q .. 4q + 3 and fetches them with two 16-byte loads per k row, so every
// broadcast X row feeds 16 output columns (half the X loads per FMA of matmul_sg_h8). The host
// prepends matmul_common.wgsl with B declared as array<vec4<u32>> and the lo / hi unpack helpers
// (needs Np % 16 == 0 and a 16-byte aligned weight offset) and generates the unrolled body.
// Where the weight is a texture (CPU adapters), the host binds it as `bt` and swaps the body of
// `wload` (TEX_LOAD): lavapipe fetches a texel as one 16-byte load per lane, while a buffer
// load runs a bounds-checked loop over the lanes for each of its 4 words.

// Weight word (8 halves) h of lane quad qc in k row 4·k4 + j; bo = that quad's word in row 4·k4.
fn wload(bo: u32, np8: u32, qc: u32, k4: u32, j: u32, h: u32) -> vec4<u32> {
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
    let q = (wg.x * nsg + sgid) * SG + lane; // column quad: vec4 columns 4q .. 4q + 3
    let col4 = 4u * q;
    let col4b = col4 + 1u;
    let col4c = col4 + 2u;
    let col4d = col4 + 3u;
    let np8 = p.np4 / 2u;
    let qc = min(q, p.np4 / 4u - 1u);
    let row0 = wg.y * TM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let bb = (p.b_off + batch * p.sb) / 2u;
    let my_row = row0 + lane * RPL;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    var acc2: array<vec4<f32>, TM>;
    var acc3: array<vec4<f32>, TM>;
    var acc4: array<vec4<f32>, TM>;
    for (var k4 = 0u; k4 < kp4; k4++) {
        let bo = bb + k4 * 4u * np8 + 2u * qc;
        let w0 = wload(bo, np8, qc, k4, 0u, 0u);
        let w1 = wload(bo, np8, qc, k4, 1u, 0u);
        let w2 = wload(bo, np8, qc, k4, 2u, 0u);
        let w3 = wload(bo, np8, qc, k4, 3u, 0u);
        let v0 = wload(bo, np8, qc, k4, 0u, 1u);
        let v1 = wload(bo, np8, qc, k4, 1u, 1u);
        let v2 = wload(bo, np8, qc, k4, 2u, 1u);
        let v3 = wload(bo, np8, qc, k4, 3u, 1u);
        let b0 = lo(w0); let e0 = hi(w0); let f0 = lo(v0); let h0 = hi(v0);
        let b1 = lo(w1); let e1 = hi(w1); let f1 = lo(v1); let h1 = hi(v1);
        let b2 = lo(w2); let e2 = hi(w2); let f2 = lo(v2); let h2 = hi(v2);
        let b3 = lo(w3); let e3 = hi(w3); let f3 = lo(v3); let h3 = hi(v3);
        //@LOAD
        //@FMA
    }
    //@STORE
}
