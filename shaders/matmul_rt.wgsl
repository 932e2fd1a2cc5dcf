// The residual from a scratch texture (after matmul_xt.wgsl): `rt` at binding 10, so the
// unrolled kernels apply the whole epilogue to their accumulators before the one store (a
// texel fetch per load; from a buffer those loads inlined per accumulator made lavapipe compile
// for many seconds).

@group(0) @binding(10) var rt: texture_storage_2d<rgba32uint, read>;

fn res_at_texture(batch: u32, row: u32, col4: u32) -> vec4<f32> {
    return bitcast<vec4<f32>>(textureLoad(rt, vec2<u32>(min(col4, p.np4 - 1u), min(row, p.m - 1u))));
}
