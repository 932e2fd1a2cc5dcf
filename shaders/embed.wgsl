// Embedding gather: out[i, :] = table[ids[i], :], or a window of d columns of every row (rows
// of length table_ld / out_ld; the offsets include the window start). Ids are checked on the
// host before dispatch; the clamp only keeps a bad id from reading outside the table. The host
// fills @TABLE_ELEM and @OUT_ELEM with f32, or with vec4<f32> (every size and offset then in
// vec4) for 16-byte aligned windows: lavapipe pays per workgroup, and a beam step's KV-cache
// reorder is dozens of these gathers.

const PER: u32 = 4u; // elements per invocation

struct Params { n: u32, d: u32, vocab: u32, table_off: u32, ids_off: u32, out_off: u32, out_ld: u32, table_ld: u32 }

@group(0) @binding(0) var<storage, read> table: array</*@TABLE_ELEM*/>;
@group(0) @binding(1) var<storage, read> ids: array<u32>;
@group(0) @binding(2) var<storage, read_write> out: array</*@OUT_ELEM*/>;
@group(0) @binding(3) var<uniform> p: Params;

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.y + gid.z * 65535u;
    if (i >= p.n) { return; }
    let id = min(ids[p.ids_off + i], p.vocab - 1u);
    for (var e = 0u; e < PER; e++) {
        let c = gid.x * PER + e;
        if (c < p.d) {
            out[p.out_off + i * p.out_ld + c] = table[p.table_off + id * p.table_ld + c];
        }
    }
}
