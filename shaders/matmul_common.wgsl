// Shared by every matmul kernel (prepended by the host, src/ops/matmul/source.rs): parameters,
// bindings and the X / B loads and the fused epilogue. The host fills the weight's element type
// (@B_ELEM: vec4<f32>, f16 pairs vec2<u32> or f16 words vec4<u32>), the texture bindings after
// binding 7 and the params binding (@TEXTURES, @PARAMS_BINDING), the B loads (@LOAD_B,
// @LOAD_BK) and where X and the residual are read from (@LOAD_X, @RES_AT: a buffer, or a
// scratch texture, matmul_xt.wgsl and matmul_rt.wgsl).
// Y (M,N) = act(X (M,K) · B (K,N) + bias) + R, batched. B is packed at load as (Kp, Np) row-major
// vec4 rows, Kp/Np = K/N rounded up to 4, zero padded.

struct Params {
    m: u32, k: u32, n: u32, np4: u32,
    sx: u32, sb: u32, sy: u32, sr: u32,      // batch strides (elements; sb in vec4)
    x_off: u32, b_off: u32, y_off: u32, r_off: u32,
    ldx: u32, ldy: u32, ldr: u32, bias_off: u32,
    // Bias and residual are runtime choices: skipped, they cost a masked load loop per output.
    // The activation is a specialization (ACT below), but for ReLU (relu = 1 with ACT 0).
    relu: u32, has_bias: u32, has_res: u32, tex_shift: u32, // tex_shift: see matmul_texel.wgsl
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> x4: array<vec4<f32>>; // same buffer as x (vec4 loads)
@group(0) @binding(2) var<storage, read> b: array</*@B_ELEM*/>;
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> res: array<f32>;
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
@group(0) @binding(6) var<storage, read> res4: array<vec4<f32>>; // same buffer as res
@group(0) @binding(7) var<storage, read_write> y4: array<vec4<f32>>; // same buffer as y
//@TEXTURES
@group(0) @binding(/*@PARAMS_BINDING*/) var<uniform> p: Params;

override XVEC: bool = false; // X rows start 16-byte aligned and K % 4 == 0
// N % 4 == 0 and Y and residual rows start 16-byte aligned: one vec4 store per output vec4
// (lavapipe runs a store as a loop over lanes, per component and per store instruction).
override YVEC: bool = false;
// Epilogue activation (matmul::Act). A specialization because CPU drivers run both sides of
// every branch with lane masks: selected at run time, lavapipe evaluated all four activations
// for every output (14% of a 197x1024x1024 matmul with none). ReLU, a max and a select, is
// the exception: ACT 0 with p.relu, so a model's plain and ReLU matmuls share a pipeline
// (lavapipe compiles each big matmul for seconds).
override ACT: u32 = 0u;

fn epilogue_act(v: f32) -> f32 {
    if (ACT == 0u) { return select(v, max(v, 0.0), p.relu != 0u); }
    return activate(v, ACT);
}

fn load_x(base: u32, row_in: u32, k4: u32) -> vec4<f32> {
    return /*@LOAD_X*/(base, min(row_in, p.m - 1u), k4); // rows past M compute values never stored
}

fn load_x_buffer(base: u32, row: u32, k4: u32) -> vec4<f32> {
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

// One vec4 of B (4 columns of one row); f16 weights unpack two u32 words.
fn load_b(i: u32) -> vec4<f32> {
    //@LOAD_B
}

// B's vec4 column c of k row 4·k4 + j, at word i of the buffer, or for f32 weights held as a
// texture (CPU adapters) its texel.
fn load_bk(i: u32, c: u32, k4: u32, j: u32) -> vec4<f32> {
    return /*@LOAD_BK*/;
}

// The epilogue in parts. store() runs them for one vec4 of Y. The unrolled kernels (the host's
// `unrolled_epilogue`) add the bias and put() every accumulator, then finish() Y row by row in a
// loop: lavapipe inlines each call before it drops dead code, so the activation and the
// residual branch inlined per accumulator made the big tiles build and compile for many
// seconds.
fn store(batch: u32, row: u32, col4: u32, v_in: vec4<f32>) {
    var v = v_in;
    if (p.has_bias != 0u) { v += bias_at(col4); }
    put(batch, row, col4, act_res(batch, row, col4, v));
}

// Y's vec4 at (row, col4), which put() stored: the activation applied, the residual added.
fn finish(batch: u32, row: u32, col4: u32) {
    if (row >= p.m || col4 >= p.np4) { return; }
    let yo = p.y_off + batch * p.sy + row * p.ldy;
    var v: vec4<f32>;
    if (YVEC) {
        v = y4[yo / 4u + col4];
    } else {
        let c = yo + 4u * col4;
        let l = yo + p.n - 1u;
        v = vec4<f32>(y[c], y[min(c + 1u, l)], y[min(c + 2u, l)], y[min(c + 3u, l)]);
    }
    put(batch, row, col4, act_res(batch, row, col4, v));
}

// act(v) + R at (row, col4): what follows the bias in every kernel.
fn act_res(batch: u32, row: u32, col4: u32, v: vec4<f32>) -> vec4<f32> {
    var o = act4(v);
    if (p.has_res != 0u) { o += res_at(batch, row, col4); }
    return o;
}

fn bias_at(col4: u32) -> vec4<f32> {
    return bias[p.bias_off + min(col4, p.np4 - 1u)];
}

fn act4(v: vec4<f32>) -> vec4<f32> {
    return vec4<f32>(epilogue_act(v.x), epilogue_act(v.y), epilogue_act(v.z), epilogue_act(v.w));
}

// The residual at (row, vec4 column col4); past M or N it reads values put() never stores.
fn res_at(batch: u32, row: u32, col4: u32) -> vec4<f32> {
    return /*@RES_AT*/(batch, row, col4);
}

fn res_at_buffer(batch: u32, row: u32, col4: u32) -> vec4<f32> {
    let ro = p.r_off + batch * p.sr + min(row, p.m - 1u) * p.ldr;
    let c = min(col4, p.np4 - 1u);
    if (YVEC) { return res4[ro / 4u + c]; }
    let l = p.n - 1u;
    return vec4<f32>(res[ro + min(4u * c, l)], res[ro + min(4u * c + 1u, l)], res[ro + min(4u * c + 2u, l)], res[ro + min(4u * c + 3u, l)]);
}

// Writes Y's vec4 at (row, col4), the columns that exist (col4 < Np/4 holds column 4·col4).
fn put(batch: u32, row: u32, col4: u32, o: vec4<f32>) {
    if (row < p.m && col4 < p.np4) {
        let yo = p.y_off + batch * p.sy + row * p.ldy;
        if (YVEC) {
            y4[yo / 4u + col4] = o;
        } else {
            // Past N the components go to the row's last column, from w down to x, so the
            // right value lands last and no store needs its own branch (lavapipe builds one
            // per accumulator in the unrolled kernels).
            let c = yo + 4u * col4;
            let l = yo + p.n - 1u;
            y[min(c + 3u, l)] = o.w;
            y[min(c + 2u, l)] = o.z;
            y[min(c + 1u, l)] = o.y;
            y[c] = o.x;
        }
    }
}
