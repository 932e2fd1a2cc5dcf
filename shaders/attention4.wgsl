// Fused multi-head attention for head dims d = 4·D4 with 16-byte aligned rows: the same
// semantics and parameters as attention.wgsl, but Q, K, V are read as vec4 and the query and
// output accumulator live in D4 vec4 registers (D4 is substituted by the host, so every loop
// over it unrolls).

const D4: u32 = /*@D4*/; // head dim / 4


@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x;
    let h = gid.y;
    let b = gid.z;
    if (i >= p.nq) { return; }
    // Offsets and strides are in f32 elements, all multiples of 4 here.
    let qo = (p.q_off + b * p.q_bs + i * p.q_ld + h * p.d) / 4u;
    var qv: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    for (var c = 0u; c < D4; c++) { qv[c] = q[qo + c] * p.scale; acc[c] = vec4<f32>(0.0); }
    var mx = -3.0e38;
    var l = 0.0;
    var nk = p.nk;
    if (CAUSAL) { nk = u32(clamp(i32(i) + p.causal_off + 1, 0, i32(p.nk))); }
    for (var j = 0u; j < nk; j++) {
        // Masked keys (causal, padding, keep mask) are skipped; the rest get their additive term.
        let term = key_term(i, j, h, b, true);
        if (term.x == 0.0) { continue; }
        let add = term.y;
        let ko = (p.k_off + kv_batch(b, j, p.k_bs) + j * p.k_ld + h * p.d) / 4u;
        var sv = vec4<f32>(0.0);
        for (var c = 0u; c < D4; c++) { sv = fma(qv[c], k[ko + c], sv); }
        let s = (sv.x + sv.y) + (sv.z + sv.w) + add;
        if (s < -3.0e38) { continue; }
        if (s > mx) {
            let corr = exp(mx - s);
            l *= corr;
            for (var c = 0u; c < D4; c++) { acc[c] *= corr; }
            mx = s;
        }
        let e = exp(s - mx);
        l += e;
        let vo = (p.v_off + kv_batch(b, j, p.v_bs) + j * p.v_ld + h * p.d) / 4u;
        for (var c = 0u; c < D4; c++) { acc[c] = fma(vec4<f32>(e), v[vo + c], acc[c]); }
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    let oo = (p.o_off + b * p.o_bs + i * p.o_ld + h * p.d) / 4u;
    for (var c = 0u; c < D4; c++) { o[oo + c] = acc[c] * inv; }
}
