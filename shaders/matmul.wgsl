// Portable matmul (no subgroups): Y (M,N) = act(X (M,K) · B (K,N) + bias) + R, batched.
// B is packed at load as (Kp, Np) row-major vec4 rows, Kp/Np = K/N rounded up to 4, zero padded,
// so PyTorch Linear (N,K) and HF Conv1D (K,N) weights share one kernel. Each invocation owns
// TM rows x 4 columns: TM vec4 loads of X and 4 of B feed 16·TM FMAs. The host unrolls the row
// loop at FMA and STORE (constant indices keep `acc` out of indexed memory, where lavapipe
// runs a rolled loop slower).

const TM: u32 = /*@TM*/; // rows per invocation, 1 to 8

@compute @workgroup_size(64)
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(workgroup_id) wg: vec3<u32>) {
    let col4 = gid.x;
    let row0 = wg.y * TM;
    let batch = wg.z;
    let c = min(col4, p.np4 - 1u);
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    for (var k4 = 0u; k4 < kp4; k4++) {
        let bo = bb + k4 * 4u * p.np4 + c;
        let b0 = load_bk(bo, c, k4, 0u);
        let b1 = load_bk(bo + p.np4, c, k4, 1u);
        let b2 = load_bk(bo + 2u * p.np4, c, k4, 2u);
        let b3 = load_bk(bo + 3u * p.np4, c, k4, 3u);
        //@FMA
    }
    //@STORE
}
