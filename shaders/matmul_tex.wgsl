// Portable matmul for f16 weights held as a texture (CPU adapters; see PackedWeight): each
// invocation owns TM rows x 8 columns, one texel (8 halves, columns 8t .. 8t + 7) per k row, so
// 4 texel fetches and TM X loads feed 32·TM FMAs per k4 step. lavapipe fetches a texel as one
// 16-byte load per lane, where a buffer load loops over the lanes for each 4-byte word: at 1–8
// rows (decoding, beams, action rows) 1.5–2x faster than matmul.wgsl on the f16 buffer.
// The host prepends matmul_common.wgsl with the texture binding `bt` and the lo / hi unpack
// helpers, and unrolls the row loop at @FMA and @STORE.

const TM: u32 = 8u; // rows per invocation (the host substitutes 1 to 8)

@compute @workgroup_size(8) // WG (host substitutes)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let t = min(gid.x, p.np4 / 2u - 1u); // texel column (vec4 columns 2t, 2t + 1)
    let col4 = 2u * gid.x;
    let col4b = col4 + 1u;
    let row0 = wg.y * TM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    var acc2: array<vec4<f32>, TM>;
    for (var k4 = 0u; k4 < kp4; k4++) {
        let w0 = textureLoad(bt, vec2<u32>(t, 4u * k4), 0);
        let w1 = textureLoad(bt, vec2<u32>(t, 4u * k4 + 1u), 0);
        let w2 = textureLoad(bt, vec2<u32>(t, 4u * k4 + 2u), 0);
        let w3 = textureLoad(bt, vec2<u32>(t, 4u * k4 + 3u), 0);
        let b0 = lo(w0); let e0 = hi(w0);
        let b1 = lo(w1); let e1 = hi(w1);
        let b2 = lo(w2); let e2 = hi(w2);
        let b3 = lo(w3); let e3 = hi(w3);
        //@FMA
    }
    //@STORE
}
