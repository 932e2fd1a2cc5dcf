// The register-row LayerNorm / RMSNorm (after norm_vec4.wgsl and norm_common.wgsl): each lane
// holds its vec4 chunks of a row in named values, so the row is read once for both statistics
// and the output; the host unrolls @BODY for the adapter's fixed subgroup size and the row's
// chunks per lane (ops/norm.rs, `source_sg_rows`). With the rows in a scratch texture (@TEXTURE:
// `xt` at binding 4) the params follow at 5. Workgroups of NSG subgroups: a constant, not the
// `num_subgroups` builtin (see source_sg_rows for why).

//@TEXTURE
@group(0) @binding(/*@PARAMS_BINDING*/) var<uniform> p: Params;

@compute @workgroup_size(/*@WG*/)
fn main(@builtin(workgroup_id) wg: vec3<u32>,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_size) sg: u32,
        @builtin(subgroup_id) sgid: u32,
        @builtin(num_subgroups) nsg: u32) {
    let unit = (wg.x + wg.y * 65535u) * /*@NSG*/u + sgid;
    //@BODY
}
