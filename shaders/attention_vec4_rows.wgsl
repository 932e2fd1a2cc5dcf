// Shared by the vec4 attention kernels (attention4.wgsl, attention_sg.wgsl, attention_dec.wgsl;
// the host prepends it after attention_common.wgsl): vec4 row bindings and the subgroup kernels'
// chunk loads.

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

