// (attention4.wgsl is this kernel for head dims that are multiples of 4: vec4 loads, and
// q / acc unrolled into registers.)
// Fused multi-head attention: O = softmax(Q·Kᵀ·scale + bias + mask)·V, one invocation per
// (query row, head, batch), online softmax over the keys (flash style: running max, sum and
// output rescaled when the max grows). Q, K, V, O are row views with their own offsets and row
// strides, so slices of a fused QKV projection or a KV cache are read in place; head h uses
// channels h·d .. h·d+d−1.
// Masking, each optional: causal (key j visible iff j ≤ i + causal_off), a mask buffer (additive
// f32 (B?, Nq, Nk), or boolean keep u32 with 0 = blocked), a key keep-vector (B, Nk) for padding,
// and a T5 relative-position bias table[bucket(j − i), h]. Blocked keys get probability exactly
// zero, as the official −1e4 replacement/addition does after float32 underflow.

const MAXD: u32 = /*@MAXD*/; // largest head dim


@group(0) @binding(0) var<storage, read> q: array<f32>;
@group(0) @binding(1) var<storage, read> k: array<f32>;
@group(0) @binding(2) var<storage, read> v: array<f32>;
@group(0) @binding(3) var<storage, read> mask: array<u32>; // f32 bits (additive) or 0/1 (keep)
@group(0) @binding(4) var<storage, read> pad: array<u32>;
@group(0) @binding(5) var<storage, read> rel: array<f32>;  // table (nb, H), then bucket LUT as u32 bits
@group(0) @binding(6) var<storage, read_write> o: array<f32>;
@group(0) @binding(7) var<uniform> p: Params;


@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    let h = gid.y;
    let b = gid.z;
    if (i >= p.nq) { return; }
    let d = p.d;
    let qo = p.q_off + b * p.q_bs + i * p.q_ld + h * d;
    var qv: array<f32, MAXD>;
    for (var c = 0u; c < d; c++) { qv[c] = q[qo + c] * p.scale; }
    var acc: array<f32, MAXD>;
    var mx = -3.0e38;
    var l = 0.0;
    var nk = p.nk;
    if (CAUSAL) { nk = u32(clamp(i32(i) + p.causal_off + 1, 0, i32(p.nk))); }
    for (var j = 0u; j < nk; j++) {
        // Masked keys (causal, padding, keep mask) are skipped; the rest get their additive term.
        let term = key_term(i, j, h, b, true);
        if (term.x == 0.0) { continue; }
        let add = term.y;
        let ko = p.k_off + kv_batch(b, j, p.k_bs) + j * p.k_ld + h * d;
        var s = 0.0;
        for (var c = 0u; c < d; c++) { s = fma(qv[c], k[ko + c], s); }
        s += add;
        if (s < -3.0e38) { continue; } // −inf additive mask
        if (s > mx) {
            let corr = exp(mx - s);
            l *= corr;
            for (var c = 0u; c < d; c++) { acc[c] *= corr; }
            mx = s;
        }
        let e = exp(s - mx);
        l += e;
        let vo = p.v_off + kv_batch(b, j, p.v_bs) + j * p.v_ld + h * d;
        for (var c = 0u; c < d; c++) { acc[c] = fma(e, v[vo + c], acc[c]); }
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    let oo = p.o_off + b * p.o_bs + i * p.o_ld + h * d;
    for (var c = 0u; c < d; c++) { o[oo + c] = acc[c] * inv; }
}
