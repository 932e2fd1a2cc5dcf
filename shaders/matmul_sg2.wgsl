// Subgroup matmul, two column groups per lane: like matmul_sg.wgsl, but each lane owns vec4
// columns c and c + SG, so every broadcast X row feeds 8 output columns (half the broadcasts
// and X loads per FMA). Same parameters, bindings and host-generated bodies.

const SG: u32 = 8u;  // subgroup size (host substitutes)
const RPL: u32 = 4u; // rows loaded per lane (host substitutes)
const TM: u32 = SG * RPL;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let col4 = (wg.x * nsg + sgid) * 2u * SG + lane;
    let col4b = col4 + SG;
    let row0 = wg.y * TM;
    let batch = wg.z;
    let c = min(col4, p.np4 - 1u);
    let cb = min(col4b, p.np4 - 1u);
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let my_row = row0 + lane * RPL;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    var acc2: array<vec4<f32>, TM>;
    for (var k4 = 0u; k4 < kp4; k4++) {
        let bo = bb + k4 * 4u * p.np4;
        let b0 = load_bk(bo + c, c, k4, 0u);
        let b1 = load_bk(bo + p.np4 + c, c, k4, 1u);
        let b2 = load_bk(bo + 2u * p.np4 + c, c, k4, 2u);
        let b3 = load_bk(bo + 3u * p.np4 + c, c, k4, 3u);
        let e0 = load_bk(bo + cb, cb, k4, 0u);
        let e1 = load_bk(bo + p.np4 + cb, cb, k4, 1u);
        let e2 = load_bk(bo + 2u * p.np4 + cb, cb, k4, 2u);
        let e3 = load_bk(bo + 3u * p.np4 + cb, cb, k4, 3u);
        //@LOAD
        //@FMA
    }
    //@STORE
}
