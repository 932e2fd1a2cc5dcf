// Bindings of the subgroup attention with K and V read as texels (the host prepends it after
// attention_common.wgsl, in place of attention_vec4_rows.wgsl): on CPU adapters the host
// copies the tensor holding K and V into a scratch texture, one texel row per tensor row
// (texel c of a row = elements 4c .. 4c + 3), as the subgroup matmuls do with X. lavapipe
// loads a storage buffer a lane and a word at a time, but a texel as one 16-byte load per lane
// (see gpu/scratch.rs). K's row j of sequence b is texel row kt_row + b·(k_bs / k_ld) + j, from
// texel column kt_col + h·D4 on (V alike; Q too where its rows are in that tensor, a fused QKV
// projection: the subgroup kernel then loads its queries from kt at qt_col, qt_row).

@group(0) @binding(0) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(1) var kt: texture_storage_2d<rgba32uint, read>;
@group(0) @binding(2) var vt: texture_storage_2d<rgba32uint, read>;
@group(0) @binding(3) var<storage, read> mask: array<u32>;
@group(0) @binding(4) var<storage, read> pad: array<u32>;
@group(0) @binding(5) var<storage, read> rel: array<f32>;
@group(0) @binding(6) var<storage, read_write> o: array<vec4<f32>>;
@group(0) @binding(7) var<uniform> p: Params;

// Chunk c of head h's part of texel row `row` (zero past the head dim).
fn chunk_k(row: u32, h: u32, c: u32) -> vec4<f32> {
    let t = textureLoad(kt, vec2<u32>(p.kt_col + h * D4 + min(c, D4 - 1u), row));
    return select(vec4<f32>(0.0), bitcast<vec4<f32>>(t), c < D4);
}
fn chunk_v(row: u32, h: u32, c: u32) -> vec4<f32> {
    let t = textureLoad(vt, vec2<u32>(p.vt_col + h * D4 + min(c, D4 - 1u), row));
    return select(vec4<f32>(0.0), bitcast<vec4<f32>>(t), c < D4);
}
