// Portable matmul (no subgroups): Y (M,N) = act(X (M,K) · B (K,N) + bias) + R, batched.
// B is packed at load as (Kp, Np) row-major vec4 rows, Kp/Np = K/N rounded up to 4, zero padded,
// so PyTorch Linear (N,K) and HF Conv1D (K,N) weights share one kernel. Each invocation owns
// TM rows x 4 columns: TM vec4 loads of X and 4 of B feed 16·TM FMAs.

const TM: u32 = 8u; // rows per invocation (the host substitutes 1, 2, 4 or 8)

struct Params {
    m: u32, k: u32, n: u32, np4: u32,
    sx: u32, sb: u32, sy: u32, sr: u32,      // batch strides (elements; sb in vec4)
    x_off: u32, b_off: u32, y_off: u32, r_off: u32,
    ldx: u32, ldy: u32, ldr: u32, bias_off: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>; // same buffer as x (vec4 loads)
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>; // B_DECL (f16 weights: array<vec2<u32>>)
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> res: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
@group(0) @binding(6) var<uniform> p: Params;

override ACT: u32 = 0u;
override HAS_BIAS: bool = false;
override HAS_RES: bool = false;
override XVEC: bool = false; // X rows start 16-byte aligned and K % 4 == 0

fn load_x(base: u32, row: u32, k4: u32) -> vec4<f32> {
    if (row >= p.m) { return vec4<f32>(0.0); }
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
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let col4 = gid.x;
    let row0 = wg.y * TM;
    let batch = wg.z;
    let c = min(col4, p.np4 - 1u);
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    for (var k4 = 0u; k4 < kp4; k4++) {
        let bo = bb + k4 * 4u * p.np4 + c;
        let b0 = load_b(bo);
        let b1 = load_b(bo + p.np4);
        let b2 = load_b(bo + 2u * p.np4);
        let b3 = load_b(bo + 3u * p.np4);
        for (var r = 0u; r < TM; r++) {
            let a = load_x(xb, row0 + r, k4);
            acc[r] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[r]))));
        }
    }
    for (var r = 0u; r < TM; r++) {
        store(batch, row0 + r, col4, acc[r]);
    }
}
