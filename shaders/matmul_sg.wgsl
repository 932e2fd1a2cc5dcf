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

struct Params {
    m: u32, k: u32, n: u32, np4: u32,
    sx: u32, sb: u32, sy: u32, sr: u32,
    x_off: u32, b_off: u32, y_off: u32, r_off: u32,
    ldx: u32, ldy: u32, ldr: u32, bias_off: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>; // B_DECL (f16 weights: array<vec2<u32>>)
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> res: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
@group(0) @binding(6) var<uniform> p: Params;

override ACT: u32 = 0u;
override HAS_BIAS: bool = false;
override HAS_RES: bool = false;
override XVEC: bool = false;

fn load_x(base: u32, row_in: u32, k4: u32) -> vec4<f32> {
    let row = min(row_in, p.m - 1u); // rows past M compute garbage that is never stored
    let o = base + row * p.ldx;
    if (XVEC) { return x4[o / 4u + k4]; }
    let k = k4 * 4u;
    var v = vec4<f32>(0.0);
    if (k < p.k) { v.x = x[o + k]; }
    if (k + 1u < p.k) { v.y = x[o + k + 1u]; }
    if (k + 2u < p.k) { v.z = x[o + k + 2u]; }
    if (k + 3u < p.k) { v.w = x[o + k + 3u]; }
    return v;
}

// One vec4 of B (4 columns of one row); the f16 variant unpacks two u32 words.
fn load_b(i: u32) -> vec4<f32> {
    return b[i]; // B_LOAD
}

fn store(batch: u32, row: u32, col4: u32, v_in: vec4<f32>) {
    if (row >= p.m || col4 >= p.np4) { return; }
    var v = v_in;
    if (HAS_BIAS) { v += bias[p.bias_off + col4]; }
    let yo = p.y_off + batch * p.sy + row * p.ldy;
    let ro = p.r_off + batch * p.sr + row * p.ldr;
    for (var i = 0u; i < 4u; i++) {
        let c = col4 * 4u + i;
        if (c < p.n) {
            var o = activate(v[i], ACT);
            if (HAS_RES) { o += res[ro + c]; }
            y[yo + c] = o;
        }
    }
}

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
        let b0 = load_b(bo);
        let b1 = load_b(bo + p.np4);
        let b2 = load_b(bo + 2u * p.np4);
        let b3 = load_b(bo + 3u * p.np4);
        //@LOAD
        //@FMA
    }
    //@STORE
}
