//! Tile choices of the subgroup kernels: row tiles, column groups per lane and workgroup
//! sizes, by adapter type and shape (costs measured on lavapipe; see BENCHMARKS.md).

/// Rows per invocation of the tiled kernel for M rows: the smallest tile (16·TR rows) that
/// holds M, up to 64 rows.
pub fn tiled_rows(m: usize) -> u32 {
    match m {
        0..=16 => 1,
        17..=32 => 2,
        _ => 4,
    }
}

/// Whether the adapter runs the tiled kernel: 256 invocations and 16 KiB of workgroup memory
/// per workgroup (WebGPU's defaults; some downlevel adapters offer a little less).
pub fn tiled_fits(l: &wgpu::Limits) -> bool {
    l.max_compute_invocations_per_workgroup >= 256
        && l.max_compute_workgroup_size_x >= 256
        && l.max_compute_workgroup_storage_size >= 16 * 1024
}

/// Largest row tile by device type: CPU adapters (lavapipe) keep accumulators in cached stack
/// memory and gain from tiles up to 64 rows; on GPUs a lane's accumulators are registers, so
/// tiles stay at 32 rows (32 vec4 = 128 registers per lane).
pub fn max_tile_rows(device: wgpu::DeviceType) -> u32 {
    match device {
        wgpu::DeviceType::Cpu => 64,
        _ => 32,
    }
}

/// Rows loaded per lane (row tile TM = sg·rpl) of the subgroup kernel for M rows: a larger
/// tile amortises the B loads over more rows (cost per row ≈ 1 + 8/TM, fitted on lavapipe),
/// padding M up to a multiple of TM wastes rows. M = 197 → TM 40 (200 rows) instead of 32 (224)
/// or 64 (256); M = 16 (T5 tokens) → TM 16. Where the f32 and f16 texture-weight kernels load X
/// from the scratch texture, `max_rows` is far lower ([`X_TEXTURE_ROWS_PER_LANE`]).
pub fn rows_per_lane(m: usize, sg: u32, max_rows: u32) -> u32 {
    let hi = (max_rows / sg).max(1);
    (1..=hi)
        .min_by(|&a, &b| {
            let cost = |r: u32| {
                let tm = (sg * r) as f64;
                (m as f64 / tm).ceil() * tm * (1.0 + 8.0 / tm)
            };
            cost(a).total_cmp(&cost(b)).then(b.cmp(&a))
        })
        .unwrap_or(1)
}

/// Column groups per lane (1, 2 or 4, at most `max`) of the f32 subgroup kernels for N/4 =
/// `np4` vec4 columns, a workgroup covering `unit` vec4 columns per group. Each doubling halves
/// the X broadcasts per FMA, but a workgroup then covers twice the columns, so N pads further
/// (with 64-wide workgroups two groups would pad N = 768 by a third). The costs per padded
/// column ([`SG2_COST`], [`SG4_COST`]) were measured on lavapipe (docs/KERNELS.md); ties keep
/// fewer groups.
pub fn column_groups(np4: usize, unit: usize, max: u32) -> u32 {
    cheapest_groups(SG4_COST, max, |g| {
        (np4.div_ceil(g as usize * unit) * g as usize * unit) as f64
    })
}

/// The column groups per lane (1, 2 or 4; at most `max`) of least `cells(groups)` × cost per
/// cell (1, [`SG2_COST`], `sg4`); ties keep fewer groups.
fn cheapest_groups(sg4: f64, max: u32, cells: impl Fn(u32) -> f64) -> u32 {
    [(1, 1.0), (2, SG2_COST), (4, sg4)]
        .into_iter()
        .filter(|&(g, _)| g <= max)
        .min_by(|a, b| (cells(a.0) * a.1).total_cmp(&(cells(b.0) * b.1)))
        .map_or(1, |(g, _)| g)
}

/// Cost per padded column of two column groups per lane, relative to one (see
/// [`column_groups`]); with X from the scratch texture too (per padded row and column, see
/// [`X_TEXTURE_ROWS_PER_LANE`]).
pub const SG2_COST: f64 = 0.82;

/// Cost per padded column of four column groups per lane, relative to one (see
/// [`column_groups`]), where X is loaded from its buffer.
pub const SG4_COST: f64 = 0.74;

/// [`SG4_COST`] of the texture-weight kernels where X comes from the scratch texture, at
/// [`X_TEXTURE_ROWS_PER_LANE`] (see there).
pub const SG4_COST_X_TEXTURE: f64 = 0.90;

/// Largest rows per lane of the f32 texture-weight subgroup kernels at one, two and four
/// column groups (and of matmul_sg_h16, four groups of f16 columns) where X comes from the
/// scratch texture (gpu/scratch.rs). With X loads that cheap, a lane's accumulators decide,
/// not how often a B texel is reused. Loading X from its buffer, larger tiles amortise the X
/// loads: there [`H16_MAX_ROWS`] holds (docs/KERNELS.md).
pub const X_TEXTURE_ROWS_PER_LANE: [u32; 3] = [4, 2, 1];

/// Cost per padded column of four column groups of the f32 texture-weight kernels, by where X
/// is loaded from.
pub fn sg4_cost(x_texture: bool) -> f64 {
    if x_texture {
        SG4_COST_X_TEXTURE
    } else {
        SG4_COST
    }
}

/// Largest row tile (rows) of the f32 texture-weight subgroup kernel at `groups` (1, 2 or 4)
/// column groups per lane, subgroup size `sg`, X from the scratch texture or its buffer,
/// within `cap` rows.
pub fn texture_rows_cap(groups: u32, sg: u32, x_texture: bool, cap: u32) -> u32 {
    let rows = if x_texture {
        sg * X_TEXTURE_ROWS_PER_LANE[groups.trailing_zeros().min(2) as usize]
    } else {
        match groups {
            4 => H16_MAX_ROWS,
            _ => cap,
        }
    };
    rows.min(cap)
}

/// Padded rows × padded vec4 columns of a texture-weight subgroup matmul of `m` rows and
/// `np4` vec4 columns at `groups` column groups per lane, workgroups of `wg` invocations, its
/// row tile by [`texture_rows_cap`].
fn padded_cells(
    m: usize,
    np4: usize,
    sg: u32,
    wg: u32,
    groups: u32,
    x_texture: bool,
    cap: u32,
) -> f64 {
    let tm = (sg * rows_per_lane(m, sg, texture_rows_cap(groups, sg, x_texture, cap))) as usize;
    let cols = groups as usize * wg as usize;
    (m.div_ceil(tm) * tm) as f64 * (np4.div_ceil(cols) * cols) as f64
}

/// Column groups per lane of an automatic f32 texture-weight subgroup matmul of `m` rows and
/// N/4 = `np4` vec4 columns, workgroups of `wg` invocations, at most `max_groups` groups: the
/// count of least cost per padded row·column × padded rows × padded columns, each at its row
/// tile ([`texture_rows_cap`]); ties keep fewer groups. Four groups cost more where X comes
/// from the scratch texture because their row tile is capped at one row per lane while two
/// groups take two; at most one subgroup's rows (`m` ≤ `sg`) every count runs one row per
/// lane, and four cost what they cost with X from its buffer (`moto bench kernels` showed
/// them the faster at 5 rows there).
pub fn texture_column_groups(
    m: usize,
    np4: usize,
    sg: u32,
    wg: u32,
    max_groups: u32,
    x_texture: bool,
    cap: u32,
) -> u32 {
    cheapest_groups(sg4_cost(x_texture && m > sg as usize), max_groups, |g| {
        padded_cells(m, np4, sg, wg, g, x_texture, cap)
    })
}

/// Cost per padded row and column of matmul_sg_h8 (8 f16 columns per lane, 16-row tiles)
/// relative to matmul_sg_h16 (16 columns, 8-row tiles), both reading X from the scratch
/// texture: per 4 k steps and 512 FMAs a lane of the first fetches 2 X texels and 4 weight
/// texels and unpacks 16 words, of the second 1, 8 and 32, so h8 is the cheaper per padded
/// cell on lavapipe once X's rows are padded apart (gpu/scratch.rs: else h8's 16 X rows per
/// subgroup share one cache set). h8 pads more rows at a few row counts (17: 32 rows against
/// 24), where this cost keeps h16.
pub const H8_COST_X_TEXTURE: f64 = 0.93;

/// Column groups per lane of an automatic f16 texture-weight subgroup matmul of `m` rows and
/// N/4 = `np4` vec4 columns (a multiple of 4): 2 (matmul_sg_h8) or 4 (matmul_sg_h16), by padded
/// rows × padded columns × [`H8_COST_X_TEXTURE`] where X comes from the scratch texture; 4
/// where it is loaded from its buffer (there the 40-row matmul_sg_h16 runs faster than
/// matmul_sg_h8, see [`H16_MAX_ROWS`]).
pub fn f16_texture_column_groups(m: usize, np4: usize, sg: u32, x_texture: bool, cap: u32) -> u32 {
    if !x_texture {
        return 4;
    }
    // One-subgroup workgroups (CPU adapters).
    if padded_cells(m, np4, sg, sg, 2, true, cap) * H8_COST_X_TEXTURE
        < padded_cells(m, np4, sg, sg, 4, true, cap)
    {
        2
    } else {
        4
    }
}

/// Fewest rows of an automatic texture-weight matmul on subgroups of up to 8 lanes (CPU
/// adapters) that run in one row tile of the subgroup kernel rather than in matmul_tex, whose
/// time grows with every row it runs; the rows past a long matmul's last row tile (see
/// `tail_rows`) alike. On lavapipe matmul_tex wins at 1–2 rows and loses from 3, by more the
/// more rows it runs; the beam-5 KV step (5 rows a matmul) gains from the subgroup kernel.
pub const SUBGROUP_MIN_ROWS: usize = 3;

/// Largest row tile of the 16-columns-per-lane kernels (matmul_sg_h16, and matmul_sg4 for f32
/// weights): 4 column groups of 40 rows are 160 vec4 accumulators per lane. On lavapipe
/// (interleaved A/B, same outputs to the bit) 40 rows beat 32, 48 and 64 for both kernels: past
/// it the accumulators spill.
pub const H16_MAX_ROWS: u32 = 40;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_tiles_follow_the_padding_cost_model() {
        let cpu = max_tile_rows(wgpu::DeviceType::Cpu);
        assert_eq!(rows_per_lane(197, 8, cpu), 5); // 40-row tiles: 200 rows instead of 224 / 256
        assert_eq!(rows_per_lane(2048, 8, cpu), 8);
        assert_eq!(rows_per_lane(56, 8, cpu), 7);
        assert_eq!(rows_per_lane(16, 8, cpu), 2);
        assert_eq!(rows_per_lane(9, 8, cpu), 2);
        assert_eq!(
            rows_per_lane(197, 32, max_tile_rows(wgpu::DeviceType::DiscreteGpu)),
            1
        );
        assert_eq!(rows_per_lane(197, 64, cpu), 1);
    }

    #[test]
    fn column_groups_weigh_padding() {
        // One-subgroup workgroups (8 vec4 columns): N = 768 takes 4, N = 30 one, N = 150 two.
        assert_eq!(column_groups(192, 8, 4), 4);
        assert_eq!(column_groups(8, 8, 4), 1);
        assert_eq!(column_groups(38, 8, 4), 2);
        // 64-wide workgroups: N = 768 would pad by a third at two groups; N = 1024 does not.
        assert_eq!(column_groups(192, 64, 2), 1);
        assert_eq!(column_groups(256, 64, 2), 2);
        assert_eq!(column_groups(192, 8, 2), 2);
        assert_eq!(column_groups(192, 8, 1), 1);
    }

    #[test]
    fn f16_texture_tiles_weigh_padding() {
        // 237 rows pad alike (240) at 16- and 8-row tiles: 8 columns per lane.
        assert_eq!(f16_texture_column_groups(237, 768, 8, true, 64), 2);
        // 197 rows: 208 against 200, 4% more, under the 7% h8 saves per padded cell; 403
        // rows: 416 against 408, 2% more.
        assert_eq!(f16_texture_column_groups(197, 256, 8, true, 64), 2);
        assert_eq!(f16_texture_column_groups(403, 192, 8, true, 64), 2);
        // 17 rows: 32 against 24.
        assert_eq!(f16_texture_column_groups(17, 256, 8, true, 64), 4);
        // N = 48 vec4 columns: 16 per workgroup at 8 columns per lane, 32 at 16 (pads to 64).
        assert_eq!(f16_texture_column_groups(17, 48, 8, true, 64), 2);
        // X from its buffer: 16 columns per lane.
        assert_eq!(f16_texture_column_groups(237, 768, 8, false, 64), 4);
    }

    #[test]
    fn texture_tiles_follow_where_x_is_loaded_from() {
        let tiles = |m, np4, x_texture| {
            let g = texture_column_groups(m, np4, 8, 8, 4, x_texture, 64);
            (
                g,
                rows_per_lane(m, 8, texture_rows_cap(g, 8, x_texture, 64)),
            )
        };
        // X from the scratch texture: two groups at 2 rows per lane (16-row tiles) at the
        // models' shapes (MAE 197×·×1024, T5 16×·×768, the GPT 237×·×3072).
        assert_eq!(tiles(197, 256, true), (2, 2));
        assert_eq!(tiles(16, 192, true), (2, 2));
        assert_eq!(tiles(237, 768, true), (2, 2));
        // N = 120 (30 vec4 columns) pads to 32 at one group of 8, at two to 32 as well.
        assert_eq!(tiles(197, 30, true), (2, 2));
        // N = 36 (9 vec4): one group pads to 16 columns, two to 16, four to 32.
        assert_eq!(tiles(64, 9, true), (2, 2));
        // One subgroup's rows (beams, 3–8 decoding rows): one row per lane at every count,
        // four groups.
        assert_eq!(tiles(5, 768, true), (4, 1));
        assert_eq!(tiles(8, 192, true), (4, 1));
        // X from its buffer: four groups at 5 rows per lane (40-row tiles).
        assert_eq!(tiles(197, 256, false), (4, 5));
        assert_eq!(
            [1, 2, 4].map(|g| texture_rows_cap(g, 8, true, 64)),
            [32, 16, 8]
        );
        assert_eq!(
            [1, 2, 4].map(|g| texture_rows_cap(g, 8, false, 64)),
            [64, 64, 40]
        );
    }
}
