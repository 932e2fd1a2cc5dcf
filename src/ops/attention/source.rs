//! WGSL sources of the attention kernels: the portable, vec4, subgroup and decoding variants,
//! generated for the adapter's subgroup size, head dim and tile shape from their templates
//! (ops/template.rs).

use crate::error::Result;
use crate::ops::template::fill;

const ATTN_COMMON: &str = include_str!("../../../shaders/attention_common.wgsl");
const SOURCE: &str = include_str!("../../../shaders/attention.wgsl");
const SOURCE4: &str = include_str!("../../../shaders/attention4.wgsl");
const SOURCE_VEC4_ROWS: &str = include_str!("../../../shaders/attention_vec4_rows.wgsl");
const SOURCE_TEX_ROWS: &str = include_str!("../../../shaders/attention_tex_rows.wgsl");
const SOURCE_SG: &str = include_str!("../../../shaders/attention_sg.wgsl");
const SOURCE_DEC: &str = include_str!("../../../shaders/attention_dec.wgsl");

/// Key u of a tile (`j{u}`, read at row `jl{u}`, clamped to the keys there are) and its row of
/// `k` or `v`: lane chunks lane, lane + SG, … into `kr{u}_{r}` or `vr{u}_{r}`. From a buffer
/// (`tex` false) the row is a vec4 index; from a texture, a texel row (`kbr` / `vbr`: the
/// sequence's first, see attention_tex_rows.wgsl).
fn load_row(which: char, u: u32, kr: u32, sg: u32, tex: bool) -> String {
    let mut s = if which == 'k' {
        format!("let j{u} = j0 + {u}u; let jl{u} = min(j{u}, p.nk - 1u);\n        ")
    } else {
        String::new()
    };
    if tex {
        s += &format!("let {which}b{u} = p.{which}t_row + select({which}br, 0u, jl{u} < p.kv_shared) + jl{u};\n        ");
    } else {
        s += &format!("let {which}b{u} = (p.{which}_off + kv_batch(b, jl{u}, p.{which}_bs) + jl{u} * p.{which}_ld + h * p.d) / 4u;\n        ");
    }
    let h = if tex { "h, " } else { "" };
    for r in 0..kr {
        s += &format!(
            "let {which}r{u}_{r} = chunk_{which}({which}b{u}, {h}lane + {}u);\n        ",
            r * sg
        );
    }
    s
}

/// `template` (the file `name`) with each constant of `consts` set to its value and each
/// marker of `bodies` filled with its generated code.
fn specialize(
    name: &str,
    template: &str,
    consts: &[(&str, u32)],
    bodies: &[(&str, &str)],
) -> Result<String> {
    let values: Vec<(&str, String)> = consts.iter().map(|(n, v)| (*n, format!("{v}u"))).collect();
    let parts: Vec<(&str, &str)> = values
        .iter()
        .map(|(n, v)| (*n, v.as_str()))
        .chain(bodies.iter().copied())
        .collect();
    fill(name, template, &parts)
}

/// Online softmax over a tile of `kt` scores `s{t}_{u}` (kept where `ok{t}_{u}`) of query slot
/// `t`: one new running max `mx{t}`, the factor `corr{t}` that rescales what came before, the
/// keys' weights `e{t}_{u}` and the running sum `l{t}`. A tile of one key takes one exp, not
/// two: of the factor and the weight, one is 1 and the other exp(−|s − mx|).
fn tile_softmax(t: &str, kt: u32) -> String {
    if kt == 1 {
        return format!(
            "let up{t} = ok{t}_0 && s{t}_0 > mx{t}; let x{t} = exp(-abs(s{t}_0 - mx{t}));\n        \
             let corr{t} = select(1.0, x{t}, up{t}); let e{t}_0 = select(select(0.0, x{t}, ok{t}_0), 1.0, up{t}); mx{t} = select(mx{t}, s{t}_0, up{t});\n        \
             l{t} = l{t} * corr{t} + e{t}_0;\n        "
        );
    }
    let mut s = format!("var m_new{t} = mx{t};\n        ");
    for u in 0..kt {
        s += &format!("m_new{t} = select(m_new{t}, max(m_new{t}, s{t}_{u}), ok{t}_{u});\n        ");
    }
    s += &format!("let corr{t} = exp(mx{t} - m_new{t}); mx{t} = m_new{t};\n        ");
    for u in 0..kt {
        s += &format!("let e{t}_{u} = select(0.0, exp(s{t}_{u} - m_new{t}), ok{t}_{u});\n        ");
    }
    let sum: Vec<String> = (0..kt).map(|u| format!("e{t}_{u}")).collect();
    s + &format!("l{t} = l{t} * corr{t} + ({});\n        ", sum.join(" + "))
}

/// Where the subgroup kernel reads its rows: Q, K and V from their buffers, K and V from a
/// texture copy of the tensor holding them, or Q too (its rows in that tensor: fused QKV).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rows {
    Buffers = 0,
    KVTexture = 1,
    QKVTexture = 2,
}

/// Source of the subgroup kernel for subgroup size `sg`, head dim 4·d4, `qpl` queries per
/// lane, `kt` keys per tile and workgroups of `wg` invocations, reading `rows` as given
/// (unrolled bodies; slot t of a lane holds `q{t}`, `acc{t}`, `mx{t}`, `l{t}`; key u of a
/// tile is `j{u}`, its score `s{t}_{u}`).
pub fn source_sg(sg: u32, d4: u32, qpl: u32, kt: u32, wg: u32, rows: Rows) -> Result<String> {
    let kr = d4.div_ceil(sg);
    let ts = 0..qpl;
    let tex = rows != Rows::Buffers;
    // The batch's first texel row of K, V and (from the texture too) Q.
    let kv_rows = if tex {
        "let kbr = b * (p.k_bs / p.k_ld);\n    let vbr = b * (p.v_bs / p.v_ld);\n    "
    } else {
        ""
    };
    let q_rows = if rows == Rows::QKVTexture {
        "let qbr = b * (p.q_bs / p.q_ld);\n    "
    } else {
        ""
    };
    let batch_rows = format!("{kv_rows}{q_rows}");
    let init: String = std::iter::once(batch_rows).chain(ts
        .clone()
        .map(|t| {
            let load = if rows == Rows::QKVTexture {
                format!("bitcast<vec4<f32>>(textureLoad(kt, vec2<u32>(p.qt_col + h * D4 + c, p.qt_row + qbr + c{t})))")
            } else {
                format!("q[qo{t} + c]")
            };
            format!(
                "let i{t} = first + {}u;\n    let live{t} = i{t} < p.nq;\n    let c{t} = min(i{t}, p.nq - 1u);\n    \
                 let qo{t} = (p.q_off + b * p.q_bs + c{t} * p.q_ld + h * p.d) / 4u;\n    \
                 var q{t}: array<vec4<f32>, D4>;\n    var acc{t}: array<vec4<f32>, D4>;\n    \
                 for (var c = 0u; c < D4; c++) {{ q{t}[c] = {load} * p.scale; acc{t}[c] = vec4<f32>(0.0); }}\n    \
                 var mx{t} = -3.0e38;\n    var l{t} = 0.0;\n    ",
                t * sg
            )
        }))
        .collect();
    // For every chunk c of a loaded row: broadcast it from its lane once, then update each query.
    let per_chunk = |regs: &str, update: &dyn Fn(u32, u32) -> String| -> String {
        (0..d4)
            .map(|c| {
                let each: String = (0..qpl).map(|t| update(t, c)).collect();
                format!(
                    "{{ let ch = subgroupBroadcast({regs}_{}, {}u); {each}}}\n        ",
                    c / sg,
                    c % sg
                )
            })
            .collect()
    };
    let mut tile = String::new();
    for u in 0..kt {
        tile += &load_row('k', u, kr, sg, tex);
        for t in ts.clone() {
            tile += &format!("var sv{t}_{u} = vec4<f32>(0.0);\n        ");
        }
        tile += &per_chunk(&format!("kr{u}"), &|t, c| {
            format!("sv{t}_{u} = fma(q{t}[{c}], ch, sv{t}_{u}); ")
        });
        for t in ts.clone() {
            tile += &format!(
                "let x{t}_{u} = key_term(c{t}, j{u}, h, b, live{t}); let s{t}_{u} = (sv{t}_{u}.x + sv{t}_{u}.y) + (sv{t}_{u}.z + sv{t}_{u}.w) + x{t}_{u}.y; \
                 let ok{t}_{u} = x{t}_{u}.x > 0.5 && s{t}_{u} >= -3.0e38;\n        "
            );
        }
    }
    for t in ts.clone() {
        tile += &tile_softmax(&t.to_string(), kt);
    }
    for u in 0..kt {
        tile += &load_row('v', u, kr, sg, tex);
        tile += &per_chunk(&format!("vr{u}"), &|t, c| {
            let prev = if u == 0 {
                format!("acc{t}[{c}] * corr{t}")
            } else {
                format!("acc{t}[{c}]")
            };
            format!("acc{t}[{c}] = fma(vec4<f32>(e{t}_{u}), ch, {prev}); ")
        });
    }
    let store: String = ts
        .map(|t| {
            format!(
                "if (live{t}) {{ let inv = select(0.0, 1.0 / l{t}, l{t} > 0.0); let oo = (p.o_off + b * p.o_bs + i{t} * p.o_ld + h * p.d) / 4u; \
                 for (var c = 0u; c < D4; c++) {{ o[oo + c] = acc{t}[c] * inv; }} }}\n    "
            )
        })
        .collect();
    let rows = if tex {
        SOURCE_TEX_ROWS
    } else {
        SOURCE_VEC4_ROWS
    };
    let kernel = specialize(
        "attention_sg.wgsl",
        SOURCE_SG,
        &[
            ("SG", sg),
            ("D4", d4),
            ("KR", kr),
            ("QPL", qpl),
            ("WG", wg),
            ("KT", kt),
        ],
        &[("INIT", &init), ("TILE", &tile), ("STORE", &store)],
    )?;
    Ok(format!("{ATTN_COMMON}\n{rows}\n{kernel}"))
}

/// Source of the decoding kernel (one subgroup per query, the head dim split over the lanes)
/// for subgroup size `sg`, head dim 4·d4, `kt` keys per tile and `nb` sequences per workgroup
/// (1, or all of them, which share a key prefix). Sequence t of a workgroup holds the lane's
/// query chunk r (chunk lane + r·SG) in `q{t}_{r}`, its output in `acc{t}_{r}`; key u of a
/// tile is `j{u}`, its score `s{t}_{u}`.
pub fn source_dec(sg: u32, d4: u32, kt: u32, nb: u32, tex: bool) -> Result<String> {
    let kr = d4.div_ceil(sg);
    let rs = 0..kr;
    let ts = 0..nb;
    let init: String = ts
        .clone()
        .map(|t| {
            let q: String = rs.clone().map(|r| format!("let q{t}_{r} = select(vec4<f32>(0.0), q[qo{t} + min(lane + {o}u, D4 - 1u)], lane + {o}u < D4) * p.scale;\n    var acc{t}_{r} = vec4<f32>(0.0);\n    ", o = r * sg)).collect();
            format!("let b{t} = wg.z * NB + {t}u;\n    let qo{t} = (p.q_off + b{t} * p.q_bs + i * p.q_ld + h * p.d) / 4u;\n    {q}var mx{t} = -3.0e38;\n    var l{t} = 0.0;\n    ")
        })
        .collect();
    // A tile of key rows (loaded once, at batch `b`) scored and accumulated for sequences `seqs`;
    // `limit` bounds the keys it may count.
    let tile = |seqs: &[u32], limit: &str| -> String {
        let mut s = String::new();
        if tex {
            s += "let kbr = b * (p.k_bs / p.k_ld); let vbr = b * (p.v_bs / p.v_ld);\n        ";
        }
        for u in 0..kt {
            s += &load_row('k', u, kr, sg, tex);
            for &t in seqs {
                let dots: Vec<String> = rs
                    .clone()
                    .map(|r| format!("dot(q{t}_{r}, kr{u}_{r})"))
                    .collect();
                s += &format!(
                    "let x{t}_{u} = key_term(i, j{u}, h, b{t}, true); let s{t}_{u} = subgroupAdd({}) + x{t}_{u}.y; let ok{t}_{u} = x{t}_{u}.x > 0.5 && j{u} < {limit} && s{t}_{u} >= -3.0e38;\n        ",
                    dots.join(" + ")
                );
            }
        }
        for &t in seqs {
            s += &tile_softmax(&t.to_string(), kt);
        }
        for u in 0..kt {
            s += &load_row('v', u, kr, sg, tex);
            for &t in seqs {
                for r in rs.clone() {
                    let prev = if u == 0 {
                        format!("acc{t}_{r} * corr{t}")
                    } else {
                        format!("acc{t}_{r}")
                    };
                    s += &format!(
                        "acc{t}_{r} = fma(vec4<f32>(e{t}_{u}), vr{u}_{r}, {prev});\n        "
                    );
                }
            }
        }
        s
    };
    let all: Vec<u32> = ts.clone().collect();
    let shared = tile(&all, "shared_end");
    let own: String = ts
        .clone()
        .map(|t| format!("for (var j0 = shared_end; j0 < my_nk; j0 += KT) {{\n        let b = b{t};\n        {}}}\n    ", tile(&[t], "my_nk")))
        .collect();
    let store: String = ts
        .flat_map(|t| {
            let oo = format!("let oo{t} = (p.o_off + b{t} * p.o_bs + i * p.o_ld + h * p.d) / 4u; let inv{t} = select(0.0, 1.0 / l{t}, l{t} > 0.0);\n    ");
            std::iter::once(oo).chain(rs.clone().map(move |r| format!("if (lane + {o}u < D4) {{ o[oo{t} + lane + {o}u] = acc{t}_{r} * inv{t}; }}\n    ", o = r * sg)))
        })
        .collect();
    let rows = if tex {
        SOURCE_TEX_ROWS
    } else {
        SOURCE_VEC4_ROWS
    };
    let kernel = specialize(
        "attention_dec.wgsl",
        SOURCE_DEC,
        &[("SG", sg), ("D4", d4), ("KR", kr), ("KT", kt), ("NB", nb)],
        &[
            ("INIT", &init),
            ("SHARED", &shared),
            ("OWN", &own),
            ("STORE", &store),
        ],
    )?;
    Ok(format!("{ATTN_COMMON}\n{rows}\n{kernel}"))
}

/// Source with the private head-dim arrays sized `maxd`.
pub fn source(maxd: u32) -> Result<String> {
    let kernel = specialize("attention.wgsl", SOURCE, &[("MAXD", maxd)], &[])?;
    Ok(format!("{ATTN_COMMON}\n{kernel}"))
}

/// Source of the vec4 kernel for head dim 4·d4.
pub fn source4(d4: u32) -> Result<String> {
    let kernel = specialize("attention4.wgsl", SOURCE4, &[("D4", d4)], &[])?;
    Ok(format!("{ATTN_COMMON}\n{SOURCE_VEC4_ROWS}\n{kernel}"))
}
