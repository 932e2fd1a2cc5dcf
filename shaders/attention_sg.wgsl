// Subgroup attention for head dims d = 4·D4 (same semantics and parameters as attention.wgsl).
// Each lane owns QPL queries (slot t: query first + t·SG); the lanes of a subgroup read every
// key and value row together: lane l loads vec4 chunks l, l+SG, … of the row and
// subgroupBroadcast hands them to the others (the matmul_sg trick: few loads per FMA on
// CPU-emulated adapters), and each broadcast chunk then feeds the QPL queries of the lane
// (lavapipe: a broadcast is a register shuffle per component, as dear as the FMAs it feeds
// when QPL = 1). The key loop is uniform across the workgroup (masked keys contribute e = 0),
// so every lane reaches every broadcast. The host generates the unrolled bodies at the @
// markers for the adapter's fixed subgroup size.

const SG: u32 = 8u;  // subgroup size (host substitutes)
const D4: u32 = 16u; // head dim / 4 (host substitutes)
const KR: u32 = 2u;  // vec4 chunks each lane loads per row = ceil(D4 / SG) (host substitutes)
const QPL: u32 = 1u; // queries per lane (host substitutes)
const WG: u32 = 64u; // invocations per workgroup: 64, or one subgroup for a few queries (host substitutes)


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

// Whether query i (head h, batch b) may see key j (x: 1 or 0), and what is added to its score (y).
fn key_term(i: u32, j: u32, h: u32, b: u32, live: bool) -> vec2<f32> {
    var my_nk = p.nk;
    if (CAUSAL) { my_nk = u32(clamp(i32(i) + p.causal_off + 1, 0, i32(p.nk))); }
    var valid = j < my_nk && live;
    var add = 0.0;
    let mrow = p.m_off + b * p.m_bs + i * p.m_ld;
    if (PAD) { valid = valid && pad[p.pad_off + b * p.pad_bs + j] != 0u; }
    if (MASK == 2u) { valid = valid && mask[mrow + min(j, p.nk - 1u)] != 0u; }
    if (MASK == 1u) { add = bitcast<f32>(mask[mrow + min(j, p.nk - 1u)]); }
    if (REL) {
        let idx = i32(j) - i32(i) + p.rel_center;
        let bucket = bitcast<u32>(rel[p.rel_lut_off + u32(max(idx, 0))]);
        add += rel[bucket * p.heads + h];
    }
    return vec2<f32>(select(0.0, 1.0, valid), add);
}

@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let h = wg.y;
    let b = wg.z;
    let first = (wg.x * nsg + sgid) * SG * QPL + lane;
    //@INIT
    // Keys some lane of the workgroup may see: a bound uniform over the workgroup.
    var nk_all = p.nk;
    if (CAUSAL) {
        nk_all = u32(clamp(i32((wg.x + 1u) * WG * QPL - 1u) + p.causal_off + 1, 0, i32(p.nk)));
    }
    for (var j = 0u; j < nk_all; j++) {
        let kb = (p.k_off + b * p.k_bs + j * p.k_ld + h * p.d) / 4u;
        //@KLOAD
        //@DOT
        //@SOFTMAX
        let vb = (p.v_off + b * p.v_bs + j * p.v_ld + h * p.d) / 4u;
        //@VLOAD
        //@ACC
    }
    //@STORE
}
