//! Tile and workgroup choices of the attention kernels per adapter kind: queries per lane,
//! keys per tile, workgroup size, and when decoding serves several sequences together.

/// Queries per lane of the subgroup kernel for `nq` queries on a `device` with subgroups of
/// `sg` lanes, K and V read from buffers or (`texture_max` given) from a texture. On CPU
/// adapters each broadcast K/V chunk costs about as much as the FMAs of one query it feeds, so
/// a subgroup's cost grows as 1 + QPL while it covers sg·QPL queries (subgroups past the last
/// query return at once): the choice minimises ⌈nq / sg·QPL⌉·(1 + QPL). From a texture, K/V
/// rows are cheaper and the lane's registers the limit (a query holds 2·D4 vec4): at most
/// `texture_max` queries per lane. GPUs keep one query per lane: its 2·D4 vec4 registers are
/// already many.
pub fn queries_per_lane(
    nq: usize,
    sg: u32,
    device: wgpu::DeviceType,
    texture_max: Option<u32>,
) -> u32 {
    if device != wgpu::DeviceType::Cpu {
        return 1;
    }
    let cost = |q: u32| nq.div_ceil((sg * q).max(1) as usize) * (1 + q as usize);
    let best = [1u32, 2, 4]
        .into_iter()
        .min_by_key(|&q| (cost(q), q))
        .unwrap_or(1);
    texture_max.map_or(best, |m| best.min(m))
}

/// Invocations per workgroup of the subgroup kernel: 64, or fewer subgroups (1, 2 or 4) where
/// they hold all `nq` queries at `qpl` per lane.
pub fn workgroup_size(nq: usize, sg: u32, qpl: u32) -> u32 {
    let subgroups = nq.div_ceil((sg * qpl).max(1) as usize).next_power_of_two() as u32;
    (subgroups * sg).min(64.max(sg))
}

/// Keys per tile of the subgroup and decoding kernels for `nk` keys on a `device`, K and V
/// read from buffers or (`texture`) from a texture. On CPU adapters, from buffers, a tile of
/// KEYS_PER_TILE_CPU keys saves per query one exp and D4 multiplies of the accumulators for
/// every key but one. From a texture a tile of one key runs faster: its rows are cheap to
/// load, and fewer of them stay live. GPUs keep one key per tile (their registers are fewer).
pub fn keys_per_tile(nk: usize, device: wgpu::DeviceType, texture: bool) -> u32 {
    if device != wgpu::DeviceType::Cpu || texture {
        return 1;
    }
    // A tile past the last key only costs masked work: keep it within the keys there are.
    let mut kt = KEYS_PER_TILE_CPU;
    while kt > 1 && kt as usize > nk {
        kt /= 2;
    }
    kt
}

const KEYS_PER_TILE_CPU: u32 = 4;

/// Most queries per lane of the subgroup attention where K and V come from a texture (CPU
/// adapters): 4 queries' registers spill on some hosts and not on others, 2 on none.
pub const TEXTURE_MAX_QUERIES_PER_LANE: u32 = 2;

/// Most sequences one decoding workgroup serves together (their state is kept per lane).
pub const DECODE_MAX_TOGETHER: usize = 8;

/// Whether the decoding kernel serves all `batch` sequences in one workgroup: where they share
/// a key prefix, on CPU adapters, where each key row then costs one load for all instead of
/// one per sequence. GPUs keep one workgroup per sequence (more workgroups to spread).
pub fn decode_together(batch: usize, shared_keys: usize, device: wgpu::DeviceType) -> bool {
    device == wgpu::DeviceType::Cpu && shared_keys > 0 && (2..=DECODE_MAX_TOGETHER).contains(&batch)
}

/// Up to this many queries per sequence and head, [`AttnKernel::Auto`] runs the decoding kernel.
/// On lavapipe both kernels cost about the same per key row loaded (the loads dominate), and the
/// decoding kernel loads each row once per query where the subgroup kernel loads it once for
/// SG·QPL queries: it wins at one query and loses from two.
pub(super) const DECODE_MAX_QUERIES: usize = 1;
