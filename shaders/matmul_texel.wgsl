// Texture weights (CPU adapters), put at matmul_common.wgsl's @TEXTURES by the host: the
// texture `bt` at binding 8 (a read-only storage texture: lavapipe's sampled fetch computes
// every lane's mip level first), and the texel fetch for the
// blocked layout (matmul::TexLayout): blocks of 64 columns (16 texels f32, 8 f16), each stored
// as Kp/4 texture rows of its 4 k rows side by side and a padding row, 2^tex_shift blocks per
// texture row.

@group(0) @binding(8) var bt: texture_storage_2d<rgba32uint, read>;

const TB_SHIFT: u32 = /*@TB_SHIFT*/; // log2 of the texels per block: 4 (f32) or 3 (f16)
const BLOCK_PAD: u32 = /*@BLOCK_PAD*/; // padding rows after each block's Kp/4 (matmul::TexLayout)

// Texel column t of k row 4·k4 + j.
fn wtexel(t: u32, k4: u32, j: u32) -> vec4<u32> {
    let blk = t >> TB_SHIFT;
    let x = ((blk & ((1u << p.tex_shift) - 1u)) << (TB_SHIFT + 2u)) | (j << TB_SHIFT) | (t & ((1u << TB_SHIFT) - 1u));
    let y = (blk >> p.tex_shift) * ((p.k + 3u) / 4u + BLOCK_PAD) + k4;
    return textureLoad(bt, vec2<u32>(x, y));
}
