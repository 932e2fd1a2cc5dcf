//! Kernels: one WGSL file per kernel family in `shaders/`, a thin dispatcher here that records it
//! into a [`Graph`](crate::gpu::Graph), and a CPU reference (f64 accumulation) in [`reference`](mod@reference).

pub mod attention;
pub mod beam;
pub mod elementwise;
pub mod embed;
pub mod matmul;
pub mod moto_mask;
pub mod norm;
pub mod patch;
pub mod reference;
pub mod resize;
pub mod softmax;
pub(crate) mod template;
pub mod uniform;
pub mod vq;

pub use matmul::{matmul, Act, Epilogue, PackedWeight, WeightLayout};

/// Shared WGSL helpers (erf, activations) prepended to kernels that use them.
pub(crate) const COMMON: &str = include_str!("../../shaders/common.wgsl");

/// A generated kernel source (one per kernel variant, subgroup size, tile, ...), built once and
/// kept for the whole program, so the pipeline cache can hold `&'static str` like every
/// embedded kernel. `name` and `args` (its sizes and switches, at most 6) name the variant;
/// `make` fails where a template does not fit its parts (ops/template.rs).
pub(crate) fn generated(
    name: &'static str,
    args: &[u64],
    make: impl FnOnce() -> crate::Result<String>,
) -> crate::Result<&'static str> {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    // A fixed-size key: looked up on every dispatch, so no formatting or allocation.
    type Sources = HashMap<(&'static str, [u64; 6]), &'static str>;
    static CACHE: OnceLock<Mutex<Sources>> = OnceLock::new();
    let mut key = [u64::MAX; 6];
    assert!(
        args.len() <= key.len(),
        "a generated kernel takes at most 6 parameters"
    );
    key[..args.len()].copy_from_slice(args);
    let mut m = CACHE
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|p| p.into_inner());
    if let Some(src) = m.get(&(name, key)) {
        return Ok(src);
    }
    let src: &'static str = Box::leak(make()?.into_boxed_str());
    m.insert((name, key), src);
    Ok(src)
}

/// Every shader source with the helpers it needs, for validation (tests/shaders.rs, `moto
/// kernels --dump` and Tint in CI) and docs.
pub fn all_shader_sources() -> crate::Result<Vec<(&'static str, String)>> {
    use matmul::ScratchReads as R;
    let (buffers, x, xr) = (
        R::default(),
        R {
            x: true,
            residual: false,
        },
        R {
            x: true,
            residual: true,
        },
    );
    let list: Vec<(&'static str, crate::Result<String>)> = vec![
        ("matmul.wgsl", matmul::portable_source(8, false)),
        ("matmul.wgsl (f16 weights)", matmul::portable_source(1, true)),
        ("matmul_sg.wgsl", matmul::subgroup_source(1, 8, 4, 64, false)),
        ("matmul_sg.wgsl (subgroup 8, 64 rows, f16 weights)", matmul::subgroup_source(1, 8, 8, 8, true)),
        ("matmul_sg.wgsl (subgroup 32)", matmul::subgroup_source(1, 32, 1, 64, false)),
        ("matmul_sg.wgsl (2 column groups)", matmul::subgroup_source(2, 8, 5, 8, false)),
        ("matmul_sg.wgsl (2 column groups, subgroup 32, f16 weights)", matmul::subgroup_source(2, 32, 1, 64, true)),
        ("matmul_sg_h8.wgsl", matmul::subgroup_h8_source(8, 5, 64)),
        ("matmul_sg_h8.wgsl (subgroup 32)", matmul::subgroup_h8_source(32, 1, 32)),
        ("matmul_sg_h16.wgsl", matmul::subgroup_h16_source(8, 5, 8)),
        ("matmul_sg_h16.wgsl (subgroup 32)", matmul::subgroup_h16_source(32, 1, 32)),
        ("matmul_sg_h16.wgsl (weight texture)", matmul::subgroup_h16_texture_source(8, 5, 8, buffers)),
        ("matmul_sg_h8.wgsl (weight texture)", matmul::subgroup_h8_texture_source(8, 8, 8, buffers)),
        ("matmul_sg_h8.wgsl (subgroup 32, weight texture)", matmul::subgroup_h8_texture_source(32, 1, 32, buffers)),
        ("matmul_sg_h16.wgsl (subgroup 32, weight texture)", matmul::subgroup_h16_texture_source(32, 1, 32, buffers)),
        ("matmul_tex.wgsl", matmul::portable_tex_source(1, 8, 8, true)),
        ("matmul_tex.wgsl (f32 weights, 5 rows)", matmul::portable_tex_source(5, 8, 8, false)),
        ("matmul_tex.wgsl (8 rows, 64 invocations, no subgroups)", matmul::portable_tex_source(8, 64, 0, true)),
        ("matmul_tex.wgsl (f32 weights, subgroup 4)", matmul::portable_tex_source(3, 8, 4, false)),
        ("matmul_sg.wgsl (1 column group, weight texture)", matmul::subgroup_texture_source(1, 8, 4, 8, buffers)),
        ("matmul_sg.wgsl (2 column groups, weight texture)", matmul::subgroup_texture_source(2, 8, 2, 8, buffers)),
        ("matmul_sg.wgsl (4 column groups, weight texture)", matmul::subgroup_texture_source(4, 8, 5, 8, buffers)),
        ("matmul_sg.wgsl (4 column groups, subgroup 32, weight texture)", matmul::subgroup_texture_source(4, 32, 1, 32, buffers)),
        ("matmul_sg.wgsl (4 column groups, weight and X textures)", matmul::subgroup_texture_source(4, 8, 5, 8, x)),
        ("matmul_sg_h16.wgsl (weight and X textures)", matmul::subgroup_h16_texture_source(8, 5, 8, x)),
        ("matmul_sg.wgsl (2 column groups, weight, X and residual textures, epilogue per accumulator)", matmul::subgroup_texture_source(2, 8, 2, 8, xr)),
        ("matmul_sg.wgsl (4 column groups, weight, X and residual textures, epilogue per accumulator)", matmul::subgroup_texture_source(4, 8, 1, 8, xr)),
        ("matmul_sg_h8.wgsl (weight, X and residual textures, epilogue per accumulator)", matmul::subgroup_h8_texture_source(8, 2, 8, xr)),
        ("matmul_sg_h16.wgsl (weight, X and residual textures, epilogue per accumulator)", matmul::subgroup_h16_texture_source(8, 1, 8, xr)),
        ("pack_x.wgsl", Ok(matmul::PACK_X.source.to_string())),
        ("matmul_tiled.wgsl", matmul::tiled_source(4, false)),
        ("matmul_tiled.wgsl (1 row per invocation, f16 weights)", matmul::tiled_source(1, true)),
        ("matmul_tiled.wgsl (2 rows per invocation)", matmul::tiled_source(2, false)),
        ("matmul_splitk.wgsl", matmul::splitk_source(1, false)),
        ("matmul_coop.wgsl (subgroups of 32)", matmul::coop_source(32, false)),
        ("matmul_coop.wgsl (subgroups of 64, f16 weights)", matmul::coop_source(64, true)),
        ("matmul_coop.wgsl emulated (subgroups of 8, f16 weights)", matmul::coop_emulated_source(8, true)),
        ("matmul_splitk.wgsl (16 rows, f16 weights)", matmul::splitk_source(16, true)),
("norm.wgsl", Ok(norm::SOURCE.to_string())),
        ("norm_sg.wgsl", Ok(norm::SOURCE_SG.to_string())),
        ("norm.wgsl vec4", Ok(norm::SOURCE_VEC4.to_string())),
        ("norm_sg.wgsl vec4", Ok(norm::SOURCE_SG_VEC4.to_string())),
        ("norm_sg_rows.wgsl (24 chunks per lane)", norm::source_sg_rows(24, 8, 8, false)),
        ("norm_sg_rows.wgsl (one-subgroup workgroups, rows read from a texture)", norm::source_sg_rows(3, 1, 8, true)),
        ("attention.wgsl (head dim 128)", attention::source(128)),
        ("attention4.wgsl", attention::source4(16)),
        ("attention4.wgsl (head dim 20)", attention::source4(5)),
        ("attention_sg.wgsl", attention::source_sg(8, 16, 1, 1, 64, attention::Rows::Buffers)),
        ("attention_sg.wgsl (4 queries per lane, 4 keys per tile)", attention::source_sg(8, 16, 4, 4, 64, attention::Rows::Buffers)),
        ("attention_sg.wgsl (subgroup 32, head dim 20, 8 keys per tile)", attention::source_sg(32, 5, 2, 8, 32, attention::Rows::Buffers)),
        ("attention_sg.wgsl (K and V from a texture)", attention::source_sg(8, 16, 4, 4, 64, attention::Rows::KVTexture)),
        ("attention_sg.wgsl (Q, K and V from a texture)", attention::source_sg(8, 16, 2, 1, 64, attention::Rows::QKVTexture)),
        ("attention_dec.wgsl", attention::source_dec(8, 16, 1, 1, false)),
        ("attention_dec.wgsl (K and V from a texture, 5 sequences together)", attention::source_dec(8, 16, 1, 5, true)),
        ("attention_dec.wgsl (4 keys per tile, 5 sequences together)", attention::source_dec(8, 16, 4, 5, false)),
        ("attention_dec.wgsl (subgroup 32, head dim 20, 2 keys per tile)", attention::source_dec(32, 5, 2, 1, false)),
        ("attention.wgsl", attention::source(64)),
        ("softmax.wgsl", Ok(softmax::SOURCE.to_string())),
        ("subgroup_probe.wgsl", crate::gpu::subgroup_probe_source(64)),
        ("beam.wgsl", Ok(beam::SOURCE.to_string())),
        ("embed.wgsl", embed::source(false)),
        ("embed.wgsl (vec4 elements)", embed::source(true)),
        ("elementwise.wgsl", Ok(elementwise::SOURCE.to_string())),
        ("copy.wgsl", Ok(elementwise::COPY_SOURCE.to_string())),
        ("patch.wgsl", Ok(patch::SOURCE.to_string())),
        ("vq.wgsl", Ok(vq::SOURCE.to_string())),
        ("moto_mask.wgsl", Ok(moto_mask::SOURCE.to_string())),
        ("peak.wgsl (8 chains of 8)", crate::bench::peak_source(8, 8)),
    ];
    list.into_iter()
        .map(|(name, src)| Ok((name, src?)))
        .collect()
}

/// Workgroups needed to cover `n` items at `per` items each.
pub(crate) fn groups(n: usize, per: usize) -> u32 {
    n.div_ceil(per) as u32
}

pub(crate) fn u32_of(n: usize, what: &str) -> crate::Result<u32> {
    u32::try_from(n).map_err(|_| crate::Error::shape(format!("{what} = {n} does not fit in u32")))
}
