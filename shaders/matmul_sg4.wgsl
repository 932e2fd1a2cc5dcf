// Subgroup matmul, four column groups per lane (f32 texture weights): lane quad q owns vec4
// columns 4q .. 4q + 3 (one 16-column texture block per lane quad), so every broadcast X row
// feeds 16 output columns. Same parameters, bindings and host-generated bodies as matmul_sg2.

const SG: u32 = 8u;  // subgroup size (host substitutes)
const RPL: u32 = 4u; // rows loaded per lane (host substitutes)
const TM: u32 = SG * RPL;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let q = (wg.x * nsg + sgid) * SG + lane;
    let col4 = 4u * q;
    let col4b = col4 + 1u;
    let col4c = col4 + 2u;
    let col4d = col4 + 3u;
    let c = min(col4, p.np4 - 1u);
    let cb = min(col4b, p.np4 - 1u);
    let cc = min(col4c, p.np4 - 1u);
    let cd = min(col4d, p.np4 - 1u);
    let row0 = wg.y * TM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let my_row = row0 + lane * RPL;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    var acc2: array<vec4<f32>, TM>;
    var acc3: array<vec4<f32>, TM>;
    var acc4: array<vec4<f32>, TM>;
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
        let f0 = load_bk(bo + cc, cc, k4, 0u);
        let f1 = load_bk(bo + p.np4 + cc, cc, k4, 1u);
        let f2 = load_bk(bo + 2u * p.np4 + cc, cc, k4, 2u);
        let f3 = load_bk(bo + 3u * p.np4 + cc, cc, k4, 3u);
        let h0 = load_bk(bo + cd, cd, k4, 0u);
        let h1 = load_bk(bo + p.np4 + cd, cd, k4, 1u);
        let h2 = load_bk(bo + 2u * p.np4 + cd, cd, k4, 2u);
        let h3 = load_bk(bo + 3u * p.np4 + cd, cd, k4, 3u);
        //@LOAD
        //@FMA
    }
    //@STORE
}
