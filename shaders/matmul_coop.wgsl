// Tensor-core matmul for GPUs with cooperative matrices of 16×16×16, f16 × f16 → f32
// (VK_KHR_cooperative_matrix: NVIDIA tensor cores, AMD WMMA). The host puts `enable f16;` and
// `enable wgpu_cooperative_matrix;` first, then matmul_common.wgsl, then this file.
// A workgroup of 4 subgroups computes a 64 × 64 tile of Y: subgroup s owns the 32 × 32 quarter
// (s / 2, s % 2) as 2 × 2 accumulator fragments. Each stage copies 32 k of X (64 × 32) and of
// B (32 × 64) into workgroup memory as f16 (zero past M's clamp, K and N), and every subgroup
// multiplies its fragments from there; the next stage's loads are issued into registers before
// this stage's multiplies, as in matmul_tiled.wgsl. X is rounded to f16 here (weights are f16
// or rounded too); accumulation stays f32.
// The epilogue goes through workgroup memory: a fragment's layout across lanes is the driver's,
// so each subgroup stores one fragment at a time to its own 16 × 16 staging block and its lanes
// then apply bias, activation and residual to whole vec4s with the bounds checks of `store`.

const SG: u32 = /*@SG*/;         // the adapter's fixed subgroup size
const WG: u32 = 4u * SG;        // 4 subgroups
const SK4: u32 = 8u;            // k4 steps (of 4 k) per stage: 32 k
const XPT: u32 = 512u / WG;     // X tile vec4 (64 rows × 8) per invocation
const BPT: u32 = 512u / WG;     // B tile vec4 (32 k × 16) per invocation

var<workgroup> xs: array<f16, 2048>; // X tile [row 0..64][k 0..32]
var<workgroup> bs: array<f16, 2048>; // B tile [k 0..32][col 0..64]
var<workgroup> cs: array<f32, 1024>; // staging: subgroup s's fragment at 256·s, [row][col]

// Element i of the stage's X tile: row i / 8, k4 step k4 + i % 8 (zero past K).
fn x_tile(xb: u32, row0: u32, k4: u32, kp4: u32, i: u32) -> vec4<f32> {
    let kk = k4 + i % SK4;
    if (kk >= kp4) { return vec4<f32>(0.0); }
    return load_x(xb, row0 + i / SK4, kk);
}

// Element i of the stage's B tile: k row 4·k4 + i / 16, vec4 column col0 + i % 16 (zero past the
// padded K; columns past N repeat the last one and are never stored).
fn b_tile(bb: u32, col0: u32, k4: u32, kp4: u32, i: u32) -> vec4<f32> {
    let kr = 4u * k4 + i / 16u;
    if (kr >= 4u * kp4) { return vec4<f32>(0.0); }
    return load_b(bb + kr * p.np4 + min(col0 + i % 16u, p.np4 - 1u));
}

// Stores subgroup `s`'s fragment, just written to its staging block, at tile rows r0.. and
// vec4 columns c0.. (4 vec4 columns × 16 rows, 64 vec4 over the subgroup's lanes).
fn store_fragment(s: u32, lane: u32, batch: u32, r0: u32, c0: u32) {
    for (var j = lane; j < 64u; j += SG) {
        let r = j / 4u;
        let c4 = j % 4u;
        let o = 256u * s + 16u * r + 4u * c4;
        store(batch, r0 + r, c0 + c4, vec4<f32>(cs[o], cs[o + 1u], cs[o + 2u], cs[o + 3u]));
    }
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32,
        @builtin(subgroup_id) s: u32, @builtin(subgroup_invocation_id) lane: u32) {
    let col0 = wg.x * 16u;       // vec4 columns
    let row0 = wg.y * 64u;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let kp4 = (p.k + 3u) / 4u;
    let xr0 = 32u * (s / 2u);    // this subgroup's rows and columns within the tile
    let bc0 = 32u * (s % 2u);
    var c00: coop_mat16x16<f32, C>;
    var c01: coop_mat16x16<f32, C>;
    var c10: coop_mat16x16<f32, C>;
    var c11: coop_mat16x16<f32, C>;
    var xr: array<vec4<f32>, XPT>;
    var br: array<vec4<f32>, BPT>;
    for (var j = 0u; j < XPT; j++) { xr[j] = x_tile(xb, row0, 0u, kp4, li + WG * j); }
    for (var j = 0u; j < BPT; j++) { br[j] = b_tile(bb, col0, 0u, kp4, li + WG * j); }
    for (var k4 = 0u; k4 < kp4; k4 += SK4) {
        for (var j = 0u; j < XPT; j++) {
            let i = li + WG * j;
            let o = (i / SK4) * 32u + 4u * (i % SK4);
            let v = vec4<f16>(xr[j]);
            xs[o] = v.x; xs[o + 1u] = v.y; xs[o + 2u] = v.z; xs[o + 3u] = v.w;
        }
        for (var j = 0u; j < BPT; j++) {
            let i = li + WG * j;
            let o = (i / 16u) * 64u + 4u * (i % 16u);
            let v = vec4<f16>(br[j]);
            bs[o] = v.x; bs[o + 1u] = v.y; bs[o + 2u] = v.z; bs[o + 3u] = v.w;
        }
        workgroupBarrier();
        let nk = k4 + SK4;
        if (nk < kp4) {
            for (var j = 0u; j < XPT; j++) { xr[j] = x_tile(xb, row0, nk, kp4, li + WG * j); }
            for (var j = 0u; j < BPT; j++) { br[j] = b_tile(bb, col0, nk, kp4, li + WG * j); }
        }
        for (var kk = 0u; kk < 32u; kk += 16u) {
            let a0 = coopLoadT<coop_mat16x16<f16, A>>(&xs[xr0 * 32u + kk], 32u);
            let a1 = coopLoadT<coop_mat16x16<f16, A>>(&xs[(xr0 + 16u) * 32u + kk], 32u);
            let b0 = coopLoadT<coop_mat16x16<f16, B>>(&bs[kk * 64u + bc0], 64u);
            let b1 = coopLoadT<coop_mat16x16<f16, B>>(&bs[kk * 64u + bc0 + 16u], 64u);
            c00 = coopMultiplyAdd(a0, b0, c00);
            c01 = coopMultiplyAdd(a0, b1, c01);
            c10 = coopMultiplyAdd(a1, b0, c10);
            c11 = coopMultiplyAdd(a1, b1, c11);
        }
        workgroupBarrier();
    }
    // Every subgroup runs the same four rounds, so the barriers are uniform.
    let st = &cs[256u * s];
    coopStoreT(c00, st, 16u);
    workgroupBarrier();
    store_fragment(s, lane, batch, row0 + xr0, col0 + bc0 / 4u);
    workgroupBarrier();
    coopStoreT(c01, st, 16u);
    workgroupBarrier();
    store_fragment(s, lane, batch, row0 + xr0, col0 + bc0 / 4u + 4u);
    workgroupBarrier();
    coopStoreT(c10, st, 16u);
    workgroupBarrier();
    store_fragment(s, lane, batch, row0 + xr0 + 16u, col0 + bc0 / 4u);
    workgroupBarrier();
    coopStoreT(c11, st, 16u);
    workgroupBarrier();
    store_fragment(s, lane, batch, row0 + xr0 + 16u, col0 + bc0 / 4u + 4u);
}
