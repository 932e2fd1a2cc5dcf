// Small-M matmul for texture weights (CPU adapters; see matmul::PackedWeight), f16 or f32:
// each invocation owns TM rows x 8 columns. Per k row it fetches one texel (f16: 8 halves) or
// two (f32: 4 floats' bits each); 4 k rows per k4 step feed 32·TM FMAs.
// X rows are shared through the subgroup: lavapipe runs a buffer load as a bounds-checked loop
// over the lanes for each 4-byte word, and every lane here needs the same X values, so each
// lane loads X at its own k4 of a chunk of SG steps and the chunk's steps broadcast them (at
// 1–8 rows these loads were ~57% of the kernel's time when every lane loaded every step). The
// last kp4 % SG steps, and adapters without subgroups (SG = 0), load X per step.
// The host prepends matmul_common.wgsl with the texture binding `bt` and, for f16, the lo / hi
// unpack helpers; it generates the weight fetch (@BLOAD), the chunk (@CHUNK), the per-step row
// bodies (@FMA) and the stores (@STORE).

const TM: u32 = /*@TM*/; // rows per invocation, 1 to 8
const SG: u32 = /*@SG*/; // subgroup size; 0: no subgroups

// Vec4 columns 2t (b) and 2t + 1 (e) of k rows 4·k4 .. 4·k4 + 3.
struct Bk { b0: vec4<f32>, b1: vec4<f32>, b2: vec4<f32>, b3: vec4<f32>, e0: vec4<f32>, e1: vec4<f32>, e2: vec4<f32>, e3: vec4<f32> }

fn bload(t: u32, k4: u32) -> Bk {
    //@BLOAD
}

@compute @workgroup_size(/*@WG*/)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>
        /*@LANE*/) {
    let t = min(gid.x, (p.np4 + 1u) / 2u - 1u); // vec4 columns 2t, 2t + 1
    let col4 = 2u * gid.x;
    let col4b = col4 + 1u;
    let row0 = wg.y * TM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    var acc2: array<vec4<f32>, TM>;
    var k4 = 0u;
    //@CHUNK
    for (; k4 < kp4; k4++) {
        let w = bload(t, k4);
        //@FMA
    }
    //@STORE
}
