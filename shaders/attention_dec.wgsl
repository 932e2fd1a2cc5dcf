// Decoding attention for a few queries per sequence (a KV-cache step: one new row per beam),
// head dims d = 4·D4; same semantics and parameters as attention.wgsl. One subgroup serves one
// (query, head, batch): lane l owns vec4 chunks l, l+SG, … of the head dim, so every lane works
// on the one live query instead of one lane in SG (attention_sg.wgsl gives each lane its own
// query). A score is the subgroupAdd of the lanes' partial dot products; the softmax runs on
// every lane alike, so the key loop is uniform. Keys go in tiles of KT (one rescale per tile).
// The host generates the unrolled bodies at the @ markers for the adapter's subgroup size.

const SG: u32 = 8u;  // subgroup size = workgroup size (host substitutes)
const D4: u32 = 16u; // head dim / 4 (host substitutes)
const KR: u32 = 2u;  // vec4 chunks each lane owns = ceil(D4 / SG) (host substitutes)
const KT: u32 = 1u;  // keys per tile (host substitutes)

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let i = wg.x;
    let h = wg.y;
    let b = wg.z;
    let qo = (p.q_off + b * p.q_bs + i * p.q_ld + h * p.d) / 4u;
    //@INIT
    var mx = -3.0e38;
    var l = 0.0;
    var my_nk = p.nk;
    if (CAUSAL) { my_nk = u32(clamp(i32(i) + p.causal_off + 1, 0, i32(p.nk))); }
    // Keys past my_nk (the last tile's tail) are masked by key_term and read clamped to row nk − 1.
    for (var j0 = 0u; j0 < my_nk; j0 += KT) {
        //@TILE
    }
    let inv = select(0.0, 1.0 / l, l > 0.0);
    let oo = (p.o_off + b * p.o_bs + i * p.o_ld + h * p.d) / 4u;
    //@STORE
}
