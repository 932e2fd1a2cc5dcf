// Decoding attention for a few queries per sequence (a KV-cache step: one new row per beam),
// head dims d = 4·D4; same semantics and parameters as attention.wgsl. One subgroup serves one
// (query, head, batch): lane l owns vec4 chunks l, l+SG, … of the head dim, so every lane works
// on the one live query instead of one lane in SG (attention_sg.wgsl gives each lane its own
// query). A score is the subgroupAdd of the lanes' partial dot products; the softmax runs on
// every lane alike, so the key loop is uniform. Keys go in tiles of KT (one rescale per tile).
// With NB > 1 one workgroup serves the query of every sequence (beams): the key rows of their
// shared prefix are then loaded once for all, where the loads, not the FMAs, cost the most.
// The host generates the unrolled bodies at the @ markers for the adapter's subgroup size, and
// prepends the row loads: from buffers (attention_vec4_rows.wgsl) or, on CPU adapters, from a
// texture copy of the KV cache's rows so far (attention_tex_rows.wgsl).

const SG: u32 = /*@SG*/; // subgroup size = workgroup size
const D4: u32 = /*@D4*/; // head dim / 4
const KR: u32 = /*@KR*/; // vec4 chunks each lane owns = ceil(D4 / SG)
const KT: u32 = /*@KT*/; // keys per tile
const NB: u32 = /*@NB*/; // sequences per workgroup: 1, or all of them

@compute @workgroup_size(SG)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(subgroup_invocation_id) lane: u32) {
    let i = wg.x;
    let h = wg.y;
    var my_nk = p.nk;
    if (CAUSAL) { my_nk = u32(clamp(i32(i) + p.causal_off + 1, 0, i32(p.nk))); }
    //@INIT
    // Key rows below kv_shared are the same for every sequence (stored in sequence 0): with
    // NB > 1 each is loaded once and scored against the NB sequences' queries.
    let shared_end = min(p.kv_shared, my_nk);
    for (var j0 = 0u; j0 < shared_end; j0 += KT) {
        let b = 0u;
        //@SHARED
    }
    // Then each sequence's own rows. Keys past the end (the last tile's tail) are masked by
    // key_term and read clamped to row nk − 1.
    //@OWN
    //@STORE
}
