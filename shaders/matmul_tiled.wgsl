// Tiled matmul for GPUs (the host prepends matmul_common.wgsl): a workgroup of 256 invocations
// computes a BM × 64 tile of Y (BM = 16·TR rows). Each stage copies 32 k of X (BM × 32) and of
// B (32 × 64) into workgroup memory, and every invocation accumulates its TR rows × 4 columns
// from there. The loads of the next stage are issued into registers before this stage's FMAs.
// GPUs hide memory latency with many resident invocations, so this kernel spreads a matmul over
// 4–16× more of them than the subgroup kernels, whose long per-lane row tiles suit CPU
// adapters (one thread there runs a whole workgroup, its accumulators in cache).

const TR: u32 = /*@TR*/;          // rows per invocation: 1, 2 or 4
const BM: u32 = 16u * TR;        // tile rows: invocation (tx, ty) owns rows ty + 16·r
const SK4: u32 = 8u;             // k4 steps (of 4 k) per stage
const XN: u32 = BM * SK4;        // X tile: vec4 of 4 k, [row][k4]
const XPT: u32 = (XN + 255u) / 256u; // X tile vec4 per invocation

var<workgroup> xs: array<vec4<f32>, XN>;
var<workgroup> bs: array<vec4<f32>, 512>; // B tile: vec4 of 4 columns, [k 0..32][col4 0..16]

// Element i of the X tile of the stage at k4: row i / SK4, k4 step k4 + i % SK4 (zero past K).
fn x_tile(xb: u32, row0: u32, k4: u32, kp4: u32, i: u32) -> vec4<f32> {
    let kk = k4 + i % SK4;
    if (i >= XN || kk >= kp4) { return vec4<f32>(0.0); }
    return load_x(xb, row0 + i / SK4, kk);
}

// Element i of the B tile of the stage at k4: k row 4·k4 + i / 16, vec4 column col0 + i % 16
// (zero past the padded K; columns past N repeat the last one and are never stored).
fn b_tile(bb: u32, col0: u32, k4: u32, kp4: u32, i: u32) -> vec4<f32> {
    let kr = 4u * k4 + i / 16u;
    if (kr >= 4u * kp4) { return vec4<f32>(0.0); }
    return load_b(bb + kr * p.np4 + min(col0 + i % 16u, p.np4 - 1u));
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let tx = li % 16u;
    let ty = li / 16u;
    let col0 = wg.x * 16u;
    let row0 = wg.y * BM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TR>;
    var xr: array<vec4<f32>, XPT>;
    for (var j = 0u; j < XPT; j++) { xr[j] = x_tile(xb, row0, 0u, kp4, li + 256u * j); }
    var br0 = b_tile(bb, col0, 0u, kp4, li);
    var br1 = b_tile(bb, col0, 0u, kp4, li + 256u);
    for (var k4 = 0u; k4 < kp4; k4 += SK4) {
        for (var j = 0u; j < XPT; j++) {
            let i = li + 256u * j;
            if (i < XN) { xs[i] = xr[j]; }
        }
        bs[li] = br0;
        bs[li + 256u] = br1;
        workgroupBarrier();
        let nk = k4 + SK4;
        if (nk < kp4) {
            for (var j = 0u; j < XPT; j++) { xr[j] = x_tile(xb, row0, nk, kp4, li + 256u * j); }
            br0 = b_tile(bb, col0, nk, kp4, li);
            br1 = b_tile(bb, col0, nk, kp4, li + 256u);
        }
        for (var s = 0u; s < SK4; s++) {
            let b0 = bs[(4u * s) * 16u + tx];
            let b1 = bs[(4u * s + 1u) * 16u + tx];
            let b2 = bs[(4u * s + 2u) * 16u + tx];
            let b3 = bs[(4u * s + 3u) * 16u + tx];
            for (var r = 0u; r < TR; r++) {
                let a = xs[(ty + 16u * r) * SK4 + s];
                acc[r] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[r]))));
            }
        }
        workgroupBarrier();
    }
    for (var r = 0u; r < TR; r++) {
        store(batch, row0 + ty + 16u * r, col0 + tx, acc[r]);
    }
}
