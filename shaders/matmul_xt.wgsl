// X from a scratch texture (CPU adapters with texture weights; put at matmul_common.wgsl's
// @TEXTURES after matmul_texel.wgsl): `xt` at binding 9, which the host fills from X (a queue
// copy or pack_x.wgsl), one texel per vec4 of X. lavapipe fetches a texel per lane in one load,
// where a buffer load loops over the lanes for each word.

@group(0) @binding(9) var xt: texture_storage_2d<rgba32uint, read>;

fn load_x_texture(base: u32, row: u32, k4: u32) -> vec4<f32> {
    return bitcast<vec4<f32>>(textureLoad(xt, vec2<u32>(k4, row)));
}
