// Subgroup attention for head dims d = 4·D4 (same semantics and parameters as attention.wgsl).
// Each lane owns QPL queries (slot t: query first + t·SG); the lanes of a subgroup read every
// key and value row together: lane l loads vec4 chunks l, l+SG, … of the row and
// subgroupBroadcast hands them to the others (the matmul_sg trick: few loads per FMA on
// CPU-emulated adapters), and each broadcast chunk then feeds the QPL queries of the lane
// (lavapipe: a broadcast is a register shuffle per component, as dear as the FMAs it feeds
// when QPL = 1). The key loop is uniform across the subgroup (masked keys contribute e = 0),
// so every lane reaches every broadcast; a subgroup past the last query returns at once. Keys go in tiles of KT: the running max and the
// rescale of the accumulators (one exp and D4 multiplies per query) happen once per tile, not
// once per key. The host generates the unrolled bodies at the @ markers for the adapter's
// fixed subgroup size.

const SG: u32 = /*@SG*/;   // subgroup size
const D4: u32 = /*@D4*/;   // head dim / 4
const KR: u32 = /*@KR*/;   // vec4 chunks each lane loads per row = ceil(D4 / SG)
const QPL: u32 = /*@QPL*/; // queries per lane
const WG: u32 = /*@WG*/;   // invocations per workgroup: 64, or one subgroup for a few queries
const KT: u32 = /*@KT*/;   // keys per tile


@compute @workgroup_size(WG)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let h = wg.y;
    let b = wg.z;
    let base = (wg.x * nsg + sgid) * SG * QPL;
    // Nothing to do past the last query, and no barrier waits (uniform per subgroup; 403
    // queries at 32 per subgroup leave 3 of 16 subgroups empty).
    if (base >= p.nq) { return; }
    let first = base + lane;
    //@INIT
    // Keys some lane of this subgroup may see: a bound uniform over the subgroup (its queries
    // are base .. base + SG·QPL − 1), which is all the broadcasts need; no barrier spans the
    // workgroup. Causal, the first subgroups of a workgroup so stop early (237 queries fit one
    // workgroup of 8 subgroups: they walked all 237 keys each, now 32 to 237).
    var nk_all = p.nk;
    if (CAUSAL) {
        nk_all = u32(clamp(i32(base + SG * QPL - 1u) + p.causal_off + 1, 0, i32(p.nk)));
    }
    // Keys past nk_all (the last tile's tail) are masked by key_term and read clamped to row nk − 1.
    for (var j0 = 0u; j0 < nk_all; j0 += KT) {
        //@TILE
    }
    //@STORE
}
