// Portable matmul (no subgroups): Y (M,N) = act(X (M,K) · B (K,N) + bias) + R, batched.
// B is packed at load as (Kp, Np) row-major vec4 rows, Kp/Np = K/N rounded up to 4, zero padded,
// so PyTorch Linear (N,K) and HF Conv1D (K,N) weights share one kernel. Each invocation owns
// TM rows x 4 columns: TM vec4 loads of X and 4 of B feed 16·TM FMAs.

const TM: u32 = 8u; // rows per invocation (the host substitutes 1, 2, 4 or 8)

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
        let b0 = load_b(bo);
        let b1 = load_b(bo + p.np4);
        let b2 = load_b(bo + 2u * p.np4);
        let b3 = load_b(bo + 3u * p.np4);
        for (var r = 0u; r < TM; r++) {
            let a = load_x(xb, row0 + r, k4);
            acc[r] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[r]))));
        }
    }
    for (var r = 0u; r < TM; r++) {
        store(batch, row0 + r, col4, acc[r]);
    }
}
