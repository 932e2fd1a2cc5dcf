// Subgroup attention for head dims d = 4·D4 (same semantics and parameters as attention.wgsl).
// Each lane owns one query; the lanes of a subgroup read every key and value row together:
// lane l loads vec4 chunks l, l+SG, … of the row and subgroupBroadcast hands them to the
// others (the matmul_sg trick: few loads per FMA on CPU-emulated adapters). The key loop is
// uniform across the workgroup (masked keys contribute e = 0), so every lane reaches every
// broadcast. The host generates the unrolled bodies at the @ markers for the adapter's fixed
// subgroup size.

const SG: u32 = 8u;  // subgroup size (host substitutes)
const D4: u32 = 16u; // head dim / 4 (host substitutes)
const KR: u32 = 2u;  // vec4 chunks each lane loads per row = ceil(D4 / SG) (host substitutes)


@group(0) @binding(0) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(1) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> mask: array<u32>;
@group(0) @binding(4) var<storage, read> pad: array<u32>;
@group(0) @binding(5) var<storage, read> rel: array<f32>;
@group(0) @binding(6) var<storage, read_write> o: array<vec4<f32>>;
@group(0) @binding(7) var<uniform> p: Params;


// Chunk c of a row starting at vec4 index `base` (zero past the head dim).
fn chunk_k(base: u32, c: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), k[base + min(c, D4 - 1u)], c < D4);
}
fn chunk_v(base: u32, c: u32) -> vec4<f32> {
    return select(vec4<f32>(0.0), v[base + min(c, D4 - 1u)], c < D4);
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let h = wg.y;
    let b = wg.z;
    let i_raw = (wg.x * nsg + sgid) * SG + lane;
    let live = i_raw < p.nq;
    let i = min(i_raw, p.nq - 1u);
    let qo = (p.q_off + b * p.q_bs + i * p.q_ld + h * p.d) / 4u;
    var qv: array<vec4<f32>, D4>;
    var acc: array<vec4<f32>, D4>;
    for (var c = 0u; c < D4; c++) { qv[c] = q[qo + c] * p.scale; acc[c] = vec4<f32>(0.0); }
    var mx = -3.0e38;
    var l = 0.0;
    // Keys this lane may see, and a bound uniform over the workgroup.
    var my_nk = p.nk;
    var nk_all = p.nk;
    if (CAUSAL) {
        my_nk = u32(clamp(i32(i) + p.causal_off + 1, 0, i32(p.nk)));
        nk_all = u32(clamp(i32(wg.x * 64u + 63u) + p.causal_off + 1, 0, i32(p.nk)));
    }
    let mrow = p.m_off + b * p.m_bs + i * p.m_ld;
    for (var j = 0u; j < nk_all; j++) {
        var valid = j < my_nk && live;
        var add = 0.0;
        if (PAD) { valid = valid && pad[p.pad_off + b * p.pad_bs + j] != 0u; }
        if (MASK == 2u) { valid = valid && mask[mrow + min(j, p.nk - 1u)] != 0u; }
        if (MASK == 1u) { add = bitcast<f32>(mask[mrow + min(j, p.nk - 1u)]); }
        if (REL) {
            let idx = i32(j) - i32(i) + p.rel_center;
            let bucket = bitcast<u32>(rel[p.rel_lut_off + u32(max(idx, 0))]);
            add += rel[bucket * p.heads + h];
        }
        let kb = (p.k_off + b * p.k_bs + j * p.k_ld + h * p.d) / 4u;
        //@KLOAD
        var sv = vec4<f32>(0.0);
        //@DOT
        let s = (sv.x + sv.y) + (sv.z + sv.w) + add;
        valid = valid && s >= -3.0e38;
        let m_new = select(mx, max(mx, s), valid);
        let corr = exp(mx - m_new);
        let e = select(0.0, exp(s - m_new), valid);
        l = l * corr + e;
        mx = m_new;
        let vb = (p.v_off + b * p.v_bs + j * p.v_ld + h * p.d) / 4u;
        //@VLOAD
        //@ACC
    }
    if (live) {
        let inv = select(0.0, 1.0 / l, l > 0.0);
        let oo = (p.o_off + b * p.o_bs + i * p.o_ld + h * p.d) / 4u;
        for (var c = 0u; c < D4; c++) { o[oo + c] = acc[c] * inv; }
    }
}
