// What a dispatch sees of its subgroups, against the size the driver reports (the host checks
// it when a device opens, src/gpu/subgroup_probe.rs). The host fills @WG, a multiple of the
// reported size. Each invocation writes the subgroup size it is told, how many lanes its
// subgroup holds (subgroupAdd of 1), the sum of their lane ids, and the subgroups per workgroup.

@group(0) @binding(0) var<storage, read_write> seen: array<u32>;

@compute @workgroup_size(/*@WG*/)
fn main(@builtin(local_invocation_index) li: u32,
        @builtin(subgroup_invocation_id) lane: u32,
        @builtin(subgroup_size) sg: u32,
        @builtin(num_subgroups) nsg: u32) {
    let o = li * 4u;
    seen[o] = sg;
    seen[o + 1u] = subgroupAdd(1u);
    seen[o + 2u] = subgroupAdd(lane);
    seen[o + 3u] = nsg;
}
