// Split-K matmul for GPUs at 1–16 rows (decoding, beams, action rows, short instructions; the
// host prepends matmul_common.wgsl): a workgroup of 256 invocations computes TM rows × 32
// columns of Y. Invocation (c, s), c < CW vec4 columns, s < KS slices, accumulates k4 steps
// s, s + KS, s + 2·KS, ... of column c for all TM rows; the KS partial sums of each output then
// meet in workgroup memory, RR rows at a time (a tree of log2 KS steps, 7 barriers per RR rows).
// Why: in the tiled kernel a matmul of ≤ 16 rows is N/64 workgroups, each running the whole K
// (12 at N = 768); here it is N/32 workgroups of invocations that each run K/KS. Adjacent
// invocations read adjacent vec4 columns of one k row: CW = 8 makes 128-byte runs.

const TM: u32 = /*@TM*/;  // rows per workgroup, 1 to 16
const CW: u32 = 8u;  // vec4 columns per workgroup
const KS: u32 = 32u; // k slices (CW · KS = 256 invocations)
const RR: u32 = /*@RR*/;  // rows reduced together: min(TM, 4), 16 KiB at 4

var<workgroup> part: array<vec4<f32>, 256u * RR>; // RR rows' partial sums, [row][s][c]

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let c = li % CW;
    let s = li / CW;
    let col4 = wg.x * CW + c;
    let cc = min(col4, p.np4 - 1u); // columns past N load the last one and are never stored
    let row0 = wg.y * TM;
    let batch = wg.z;
    let xb = p.x_off + batch * p.sx;
    let bb = p.b_off + batch * p.sb;
    let kp4 = (p.k + 3u) / 4u;
    var acc: array<vec4<f32>, TM>;
    for (var k4 = s; k4 < kp4; k4 += KS) {
        let bo = bb + k4 * 4u * p.np4 + cc;
        let b0 = load_b(bo);
        let b1 = load_b(bo + p.np4);
        let b2 = load_b(bo + 2u * p.np4);
        let b3 = load_b(bo + 3u * p.np4);
        for (var r = 0u; r < TM; r++) {
            let a = load_x(xb, row0 + r, k4);
            acc[r] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[r]))));
        }
    }
    for (var r0 = 0u; r0 < TM; r0 += RR) {
        for (var j = 0u; j < RR; j++) {
            if (r0 + j < TM) { part[j * 256u + li] = acc[r0 + j]; }
        }
        workgroupBarrier();
        for (var h = KS / 2u; h > 0u; h = h / 2u) {
            if (s < h) {
                for (var j = 0u; j < RR; j++) { part[j * 256u + li] += part[j * 256u + li + h * CW]; }
            }
            workgroupBarrier();
        }
        if (s == 0u) {
            for (var j = 0u; j < RR; j++) {
                if (r0 + j < TM) { store(batch, row0 + r0 + j, col4, part[j * 256u + c]); }
            }
        }
        workgroupBarrier(); // the next rows overwrite `part`
    }
}
