//! Kernel sources: the WGSL templates of shaders/ filled for one kernel choice (ops/template.rs):
//! their unrolled bodies generated for a subgroup size, row tile and column groups, and
//! matmul_common.wgsl filled for where the weight, X and the residual are read from.

use crate::error::Result;
use crate::ops::template::fill;
use crate::ops::COMMON;

const MATMUL_COMMON: &str = include_str!("../../../shaders/matmul_common.wgsl");
const TEXEL: &str = include_str!("../../../shaders/matmul_texel.wgsl");
const X_TEXTURE: &str = include_str!("../../../shaders/matmul_xt.wgsl");
const RES_TEXTURE: &str = include_str!("../../../shaders/matmul_rt.wgsl");
const PORTABLE: &str = include_str!("../../../shaders/matmul.wgsl");
const SUBGROUP: &str = include_str!("../../../shaders/matmul_sg.wgsl");
const SUBGROUP_H8: &str = include_str!("../../../shaders/matmul_sg_h8.wgsl");
const SUBGROUP_H16: &str = include_str!("../../../shaders/matmul_sg_h16.wgsl");
const PORTABLE_TEX: &str = include_str!("../../../shaders/matmul_tex.wgsl");
const TILED: &str = include_str!("../../../shaders/matmul_tiled.wgsl");
const SPLITK: &str = include_str!("../../../shaders/matmul_splitk.wgsl");
const COOP: &str = include_str!("../../../shaders/matmul_coop.wgsl");

/// How a kernel holds the weight B in its buffer (binding 2).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Weights {
    /// vec4<f32>: 4 columns of one k row.
    F32,
    /// vec2<u32>: 4 f16 columns, unpacked by load_b.
    F16Pairs,
    /// vec4<u32>: 8 f16 columns, which the kernel unpacks itself (lo / hi).
    F16Words,
}

/// Where a texture-weight subgroup kernel reads X and the residual from: their buffers, or
/// scratch textures the host fills first (gpu/scratch.rs; the residual only where X is one).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct ScratchReads {
    pub x: bool,
    pub residual: bool,
}

/// What matmul_common.wgsl is filled with: the weight's buffer type, whether it is a texture
/// (binding 8), and the scratch textures (bindings 9, 10).
#[derive(Clone, Copy, Debug)]
struct Io {
    weights: Weights,
    texture: bool,
    reads: ScratchReads,
}

impl Io {
    fn buffer(weights: Weights) -> Io {
        Io {
            weights,
            texture: false,
            reads: ScratchReads::default(),
        }
    }
    fn texture(weights: Weights) -> Io {
        Io {
            weights,
            texture: true,
            reads: ScratchReads::default(),
        }
    }
    fn texture_reading(weights: Weights, reads: ScratchReads) -> Io {
        Io {
            weights,
            texture: true,
            reads: ScratchReads {
                residual: reads.x && reads.residual,
                ..reads
            },
        }
    }
}

/// The texel fetch of matmul_texel.wgsl for the texture layout of f16 or f32 weights (their
/// block width and padding rows, from matmul::TexLayout).
fn texel(f16: bool) -> Result<String> {
    let shift = super::weight::tex_block(f16).trailing_zeros();
    fill(
        "matmul_texel.wgsl",
        TEXEL,
        &[
            ("TB_SHIFT", &format!("{shift}u")),
            (
                "BLOCK_PAD",
                &format!("{}u", super::weight::TEX_BLOCK_PAD_ROWS),
            ),
        ],
    )
}

/// matmul_common.wgsl filled for `io`.
fn matmul_common(io: Io) -> Result<String> {
    let (elem, load_b) = match io.weights {
        Weights::F32 => ("vec4<f32>", "return b[i];"),
        Weights::F16Pairs => (
            "vec2<u32>",
            "let w = b[i]; return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y));",
        ),
        // The kernels of f16 words load B themselves.
        Weights::F16Words => ("vec4<u32>", "return vec4<f32>(f32(i));"),
    };
    let f32_texture = io.texture && io.weights == Weights::F32;
    let mut textures = String::new();
    if io.texture {
        textures += &texel(io.weights != Weights::F32)?;
    }
    if io.reads.x {
        textures += X_TEXTURE;
    }
    if io.reads.residual {
        textures += RES_TEXTURE;
    }
    let params = 8 + io.texture as u32 + io.reads.x as u32 + io.reads.residual as u32;
    fill(
        "matmul_common.wgsl",
        MATMUL_COMMON,
        &[
            ("B_ELEM", elem),
            ("TEXTURES", &textures),
            ("PARAMS_BINDING", &params.to_string()),
            (
                "LOAD_X",
                if io.reads.x {
                    "load_x_texture"
                } else {
                    "load_x_buffer"
                },
            ),
            ("LOAD_B", load_b),
            (
                "LOAD_BK",
                if f32_texture {
                    "bitcast<vec4<f32>>(wtexel(c, k4, j))"
                } else {
                    "load_b(i)"
                },
            ),
            (
                "RES_AT",
                if io.reads.residual {
                    "res_at_texture"
                } else {
                    "res_at_buffer"
                },
            ),
        ],
    )
}

/// The whole source of a matmul kernel: the shared helpers, matmul_common.wgsl for `io`, the
/// f16 word helpers where the weight is held as words of 8 halves, then `kernel`.
fn kernel_source(io: Io, kernel: &str) -> Result<String> {
    const UNPACK: &str = "// Words of 8 halves: columns 0-3 (lo) and 4-7 (hi), widened to f32.\n\
fn lo(w: vec4<u32>) -> vec4<f32> { return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y)); }\n\
fn hi(w: vec4<u32>) -> vec4<f32> { return vec4<f32>(unpack2x16float(w.z), unpack2x16float(w.w)); }\n";
    let unpack = if io.weights == Weights::F16Words {
        UNPACK
    } else {
        ""
    };
    Ok(format!(
        "{COMMON}\n{}\n{unpack}\n{kernel}",
        matmul_common(io)?
    ))
}

/// The buffer weight type of the f32 kernels' f16 variants.
fn pairs_if(f16: bool) -> Weights {
    if f16 {
        Weights::F16Pairs
    } else {
        Weights::F32
    }
}

/// Source of the portable kernel with `tm` rows per invocation, its row loop unrolled.
pub fn portable_source(tm: u32, f16: bool) -> Result<String> {
    let fma: String = (0..tm)
        .map(|r| format!("{{ let a = load_x(xb, row0 + {r}u, k4); acc[{r}] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[{r}])))); }}\n        "))
        .collect();
    let kernel = fill(
        "matmul.wgsl",
        PORTABLE,
        &[
            ("TM", &format!("{tm}u")),
            ("FMA", &fma),
            ("STORE", &unrolled_epilogue(tm, 1, false)),
        ],
    )?;
    kernel_source(Io::buffer(pairs_if(f16)), &kernel)
}

/// Source of the tiled kernel with `tr` rows per invocation (tiles of 16·tr rows).
pub fn tiled_source(tr: u32, f16: bool) -> Result<String> {
    let kernel = fill("matmul_tiled.wgsl", TILED, &[("TR", &format!("{tr}u"))])?;
    kernel_source(Io::buffer(pairs_if(f16)), &kernel)
}

/// Source of the split-K kernel with `tm` rows per workgroup.
pub fn splitk_source(tm: u32, f16: bool) -> Result<String> {
    let kernel = fill(
        "matmul_splitk.wgsl",
        SPLITK,
        &[
            ("TM", &format!("{tm}u")),
            ("RR", &format!("{}u", tm.min(4))),
        ],
    )?;
    kernel_source(Io::buffer(pairs_if(f16)), &kernel)
}

/// The cooperative-matrix kernel for subgroup size `sg`, with the `enable` directives that
/// must open the module (`coop`: the cooperative-matrix one too; [`coop_emulated_source`]
/// leaves it out).
fn coop_kernel(sg: u32, f16: bool, coop: bool) -> Result<String> {
    let kernel = fill("matmul_coop.wgsl", COOP, &[("SG", &format!("{sg}u"))])?;
    let enable = if coop {
        "enable f16;\nenable wgpu_cooperative_matrix;\n"
    } else {
        "enable f16;\n"
    };
    Ok(format!(
        "{enable}{}",
        kernel_source(Io::buffer(pairs_if(f16)), &kernel)?
    ))
}

/// Source of the cooperative-matrix kernel for subgroup size `sg`.
pub fn coop_source(sg: u32, f16: bool) -> Result<String> {
    coop_kernel(sg, f16, true)
}

/// [`coop_source`] with its cooperative-matrix operations done by plain loads and FMAs, for
/// adapters without them (the tests on lavapipe): every other line of the kernel (tile loads,
/// f16 staging, fragment offsets, the staged epilogue) runs as written. A fragment becomes the
/// 256 / `sg` elements a lane owns (element l + sg·j); a loaded A or B fragment becomes its
/// offset in workgroup memory, read when it is multiplied, which the stage's barriers make
/// the same values. The rewrite follows matmul_coop.wgsl's lines (a unit test checks that no
/// cooperative-matrix operation is left).
pub fn coop_emulated_source(sg: u32, f16: bool) -> Result<String> {
    let src = coop_kernel(sg, f16, false)?;
    let fe = 256 / sg;
    let emu = format!(
        "struct Frag {{ v: array<f32, {fe}> }}
// C (16 × 16) += A (16 × 16 at xs[a], row stride 32) · B (16 × 16 at bs[b], row stride 64).
fn emu_mma(a: u32, b: u32, acc: Frag, lane: u32) -> Frag {{
    var o = acc;
    for (var j = 0u; j < {fe}u; j++) {{
        let e = lane + SG * j;
        var sum = o.v[j];
        for (var k = 0u; k < 16u; k++) {{ sum += f32(xs[a + (e / 16u) * 32u + k]) * f32(bs[b + k * 64u + e % 16u]); }}
        o.v[j] = sum;
    }}
    return o;
}}
fn emu_store(c: Frag, at: u32, lane: u32) {{
    for (var j = 0u; j < {fe}u; j++) {{ let e = lane + SG * j; cs[at + (e / 16u) * 16u + e % 16u] = c.v[j]; }}
}}
"
    );
    let mut out = String::with_capacity(src.len() + emu.len());
    for line in src.lines() {
        let t = line.trim_start();
        let ind = &line[..line.len() - t.len()];
        let new = if let Some(v) = t
            .strip_prefix("var ")
            .and_then(|r| r.strip_suffix(": coop_mat16x16<f32, C>;"))
        {
            format!("{ind}var {v}: Frag;")
        } else if let Some((lhs, rest)) = t.split_once(" = coopLoadT<coop_mat16x16<f16, ") {
            // `let a0 = coopLoadT<coop_mat16x16<f16, A>>(&xs[OFF], 32u);` → `let a0 = OFF;`
            let off = rest
                .split_once(">>(&")
                .and_then(|(_, r)| r.split_once('['))
                .and_then(|(_, r)| r.rsplit_once("], "))
                .map_or(rest, |(o, _)| o);
            format!("{ind}{lhs} = {off};")
        } else if let Some((lhs, args)) = t.split_once(" = coopMultiplyAdd(") {
            format!(
                "{ind}{lhs} = emu_mma({}, lane);",
                args.trim_end_matches(");")
            )
        } else if let Some(args) = t.strip_prefix("coopStoreT(") {
            let c = args.split(',').next().unwrap_or_default();
            format!("{ind}emu_store({c}, 256u * s, lane);")
        } else if t.starts_with("let st = &cs[") {
            continue;
        } else {
            line.to_string()
        };
        out.push_str(&new);
        out.push('\n');
        if t.starts_with("var<workgroup> cs:") {
            out.push_str(&emu);
        }
    }
    Ok(out)
}

/// Accumulator, B value and output column names of column group g in the subgroup kernels.
const ACC: [&str; 8] = [
    "acc", "acc2", "acc3", "acc4", "acc5", "acc6", "acc7", "acc8",
];

const BVAL: [&str; 8] = ["b", "e", "f", "h", "g4", "g5", "g6", "g7"];

const COL: [&str; 8] = [
    "col4", "col4b", "col4c", "col4d", "col4e", "col4f", "col4g", "col4h",
];

/// Unrolled load, FMA and store bodies of the subgroup kernels with `groups` column groups per
/// lane (matmul_sg 1, matmul_sg2 and matmul_sg_h8 2, matmul_sg_h16 4): lane j's X rows reach
/// every lane by subgroupBroadcast and feed each group's 4-FMA chain.
fn group_bodies(sg: u32, rpl: u32, groups: usize, direct: bool) -> (String, String, String) {
    let load: String = (0..rpl)
        .map(|i| format!("let a{i} = load_x(xb, my_row + {i}u, k4);\n        "))
        .collect();
    let mut fma = String::new();
    for j in 0..sg {
        for i in 0..rpl {
            let r = j * rpl + i;
            fma.push_str(&format!("{{ let a = subgroupBroadcast(a{i}, {j}u);"));
            for g in 0..groups {
                let (acc, b) = (ACC[g], BVAL[g]);
                fma.push_str(&format!(" {acc}[{r}] = fma(vec4<f32>(a.x), {b}0, fma(vec4<f32>(a.y), {b}1, fma(vec4<f32>(a.z), {b}2, fma(vec4<f32>(a.w), {b}3, {acc}[{r}]))));"));
            }
            fma.push_str(" }\n        ");
        }
    }
    (load, fma, unrolled_epilogue(sg * rpl, groups, direct))
}

/// The epilogue of a kernel whose `rows` × `groups` accumulators (ACC, at vec4 columns COL of
/// rows row0 + r) are unrolled: the bias added and Y stored per accumulator, then the
/// activation and the residual applied to Y in a loop over the rows (matmul_common.wgsl:
/// `finish`), so that their code is inlined once per column group, not per accumulator:
/// lavapipe inlines every call before it drops the dead ones, and store() per accumulator made
/// the big tiles build and compile for many seconds. With `direct` (X and the residual read
/// from scratch textures, see matmul_rt.wgsl) the activation and the residual are applied to
/// every accumulator before its store instead, and no loop reads Y back.
fn unrolled_epilogue(rows: u32, groups: usize, direct: bool) -> String {
    let each = |f: &dyn Fn(u32, usize) -> String| -> String {
        (0..rows)
            .map(|r| (0..groups).map(|g| f(r, g)).collect::<String>() + "\n    ")
            .collect()
    };
    let biases: String = (0..groups)
        .map(|g| format!("let bias{g} = bias_at({});\n        ", COL[g]))
        .collect();
    let finish: String = (0..groups)
        .map(|g| format!("finish(batch, row0 + r, {}); ", COL[g]))
        .collect();
    let acts: String = (0..rows)
        .flat_map(|r| (0..groups).map(move |g| format!("{a}[{r}] = act4({a}[{r}]); ", a = ACC[g])))
        .collect();
    let res: String = (0..rows)
        .flat_map(|r| {
            (0..groups).map(move |g| {
                format!(
                    "{}[{r}] += res_at(batch, row0 + {r}u, {}); ",
                    ACC[g], COL[g]
                )
            })
        })
        .collect();
    let bias = format!(
        "if (p.has_bias != 0u) {{\n        {biases}{}}}\n    ",
        each(&|r, g| format!("{}[{r}] += bias{g}; ", ACC[g]))
    );
    let put = each(&|r, g| format!("put(batch, row0 + {r}u, {}, {}[{r}]); ", COL[g], ACC[g]));
    if direct {
        format!("{bias}if (ACT != 0u || p.relu != 0u) {{ {acts}}}\n    if (p.has_res != 0u) {{ {res}}}\n    {put}")
    } else {
        format!("{bias}{put}if (ACT != 0u || p.relu != 0u || p.has_res != 0u) {{\n        for (var r = 0u; r < {rows}u; r++) {{ {finish}}}\n    }}")
    }
}

/// Column indices (col4.., clamped c..), accumulators and B loads of matmul_sg.wgsl with `groups`
/// column groups per lane (the other kernels declare theirs).
fn column_group_bodies(groups: usize) -> (String, String, String) {
    const CLAMPED: [&str; 8] = ["c", "cb", "cc", "cd", "ce", "cf", "cg", "ch"];
    let mut cols = match groups {
        1 => "let col4 = unit * SG + lane;\n    ".to_string(),
        2 => "let col4 = unit * 2u * SG + lane;\n    let col4b = col4 + SG;\n    ".to_string(),
        // A lane's 4 or 8 consecutive vec4 columns.
        g => {
            format!("let q = unit * SG + lane;\n    let col4 = {g}u * q;\n    ")
                + &(1..g)
                    .map(|i| format!("let {} = col4 + {i}u;\n    ", COL[i]))
                    .collect::<String>()
        }
    };
    let (mut acc, mut bload) = (String::new(), String::new());
    for g in 0..groups {
        let (c, b) = (CLAMPED[g], BVAL[g]);
        cols.push_str(&format!("let {c} = min({}, p.np4 - 1u);\n    ", COL[g]));
        acc.push_str(&format!("var {}: array<vec4<f32>, TM>;\n    ", ACC[g]));
        for j in 0..4 {
            bload.push_str(&format!(
                "let {b}{j} = load_bk(bo + {j}u * p.np4 + {c}, {c}, k4, {j}u);\n        "
            ));
        }
    }
    (cols, acc, bload)
}

/// Source of the subgroup kernel (matmul_sg.wgsl) with `groups` column groups per lane (1, 2
/// or 4: dispatched as matmul_sg, matmul_sg2, matmul_sg4), for subgroup size `sg`, `rpl` rows
/// loaded per lane (row tile TM = sg·rpl) and workgroups of `wg` invocations, reading the
/// weight from a buffer (f32, or f16 pairs with `f16`).
pub fn subgroup_source(groups: usize, sg: u32, rpl: u32, wg: u32, f16: bool) -> Result<String> {
    let kernel = subgroup_kernel(groups, sg, rpl, wg, false)?;
    kernel_source(Io::buffer(pairs_if(f16)), &kernel)
}

/// [`subgroup_source`] reading f32 weights from a texture, X and the residual as `reads` says.
pub fn subgroup_texture_source(
    groups: usize,
    sg: u32,
    rpl: u32,
    wg: u32,
    reads: ScratchReads,
) -> Result<String> {
    let io = Io::texture_reading(Weights::F32, reads);
    kernel_source(
        io,
        &subgroup_kernel(groups, sg, rpl, wg, io.reads.residual)?,
    )
}

/// matmul_sg.wgsl filled for `groups` column groups per lane; `direct`: the epilogue applied to
/// the accumulators (the residual read from its scratch texture).
fn subgroup_kernel(groups: usize, sg: u32, rpl: u32, wg: u32, direct: bool) -> Result<String> {
    let (cols, acc, bload) = column_group_bodies(groups);
    let (load, fma, store) = group_bodies(sg, rpl, groups, direct);
    fill(
        "matmul_sg.wgsl",
        SUBGROUP,
        &[
            ("SG", &format!("{sg}u")),
            ("RPL", &format!("{rpl}u")),
            ("WG", &wg.to_string()),
            ("COLS", &cols),
            ("ACC", &acc),
            ("BLOAD", &bload),
            ("LOAD", &load),
            ("FMA", &fma),
            ("STORE", &store),
        ],
    )
}

/// An f16-word kernel (matmul_sg_h8.wgsl: `groups` 2, 8 columns per lane; matmul_sg_h16.wgsl:
/// 4, 16 columns) filled for subgroup size `sg`, `rpl` rows loaded per lane and workgroups of
/// `wg`, loading its weight words with `w_load`.
#[allow(clippy::too_many_arguments)]
fn words_kernel(
    (name, text): (&str, &str),
    groups: usize,
    sg: u32,
    rpl: u32,
    wg: u32,
    w_load: &str,
    direct: bool,
) -> Result<String> {
    let (load, fma, store) = group_bodies(sg, rpl, groups, direct);
    fill(
        name,
        text,
        &[
            ("SG", &format!("{sg}u")),
            ("RPL", &format!("{rpl}u")),
            ("WG", &wg.to_string()),
            ("W_LOAD", w_load),
            ("LOAD", &load),
            ("FMA", &fma),
            ("STORE", &store),
        ],
    )
}

const H8: (&str, &str) = ("matmul_sg_h8.wgsl", SUBGROUP_H8);
const H16: (&str, &str) = ("matmul_sg_h16.wgsl", SUBGROUP_H16);

/// Source of the f16-weight kernel with 8 columns per lane (matmul_sg_h8.wgsl) for workgroups
/// of `wg` invocations, its weight in a buffer.
pub fn subgroup_h8_source(sg: u32, rpl: u32, wg: u32) -> Result<String> {
    let kernel = words_kernel(H8, 2, sg, rpl, wg, "b[bo + j * np8]", false)?;
    kernel_source(Io::buffer(Weights::F16Words), &kernel)
}

/// [`subgroup_h8_source`] reading a texture weight (a lane's texel per k row holds its 8
/// columns), X and the residual as `reads` says.
pub fn subgroup_h8_texture_source(
    sg: u32,
    rpl: u32,
    wg: u32,
    reads: ScratchReads,
) -> Result<String> {
    let io = Io::texture_reading(Weights::F16Words, reads);
    let kernel = words_kernel(H8, 2, sg, rpl, wg, "wtexel(qc, k4, j)", io.reads.residual)?;
    kernel_source(io, &kernel)
}

/// Source of the f16-weight kernel with 16 columns per lane (matmul_sg_h16.wgsl) for workgroups
/// of `wg` invocations, its weight in a buffer.
pub fn subgroup_h16_source(sg: u32, rpl: u32, wg: u32) -> Result<String> {
    let kernel = words_kernel(H16, 4, sg, rpl, wg, "b[bo + h + j * np8]", false)?;
    kernel_source(Io::buffer(Weights::F16Words), &kernel)
}

/// [`subgroup_h16_source`] reading a texture weight, X and the residual as `reads` says.
pub fn subgroup_h16_texture_source(
    sg: u32,
    rpl: u32,
    wg: u32,
    reads: ScratchReads,
) -> Result<String> {
    let io = Io::texture_reading(Weights::F16Words, reads);
    let kernel = words_kernel(
        H16,
        4,
        sg,
        rpl,
        wg,
        "wtexel(2u * qc + h, k4, j)",
        io.reads.residual,
    )?;
    kernel_source(io, &kernel)
}

/// Source of the small-M kernel for texture weights (matmul_tex.wgsl), f16 or f32, with `tm`
/// rows per invocation for workgroups of `wg` invocations; `sg` (the subgroup size, 0 without
/// subgroups) sets the chunk of k4 steps whose X values the lanes load once and broadcast.
pub fn portable_tex_source(tm: u32, wg: u32, sg: u32, f16: bool) -> Result<String> {
    let chain = |acc: &str, b: &str, r: u32| {
        format!("{acc}[{r}] = fma(vec4<f32>(a.x), w.{b}0, fma(vec4<f32>(a.y), w.{b}1, fma(vec4<f32>(a.z), w.{b}2, fma(vec4<f32>(a.w), w.{b}3, {acc}[{r}]))));")
    };
    let rows = |a: &dyn Fn(u32) -> String| -> String {
        (0..tm)
            .map(|r| {
                format!(
                    "{{ let a = {}; {} {} }}\n        ",
                    a(r),
                    chain("acc", "b", r),
                    chain("acc2", "e", r)
                )
            })
            .collect()
    };
    let fma = rows(&|r| format!("load_x(xb, row0 + {r}u, k4)"));
    let chunk = if sg == 0 {
        String::new()
    } else {
        let loads: String = (0..tm)
            .map(|r| format!("let x{r} = load_x(xb, row0 + {r}u, kx);\n        "))
            .collect();
        let steps: String = (0..sg)
            .map(|s| {
                format!(
                    "{{\n        let w = bload(t, k4 + {s}u);\n        {}}}\n        ",
                    rows(&|r| format!("subgroupBroadcast(x{r}, {s}u)"))
                )
            })
            .collect();
        format!("for (; k4 + SG <= kp4; k4 += SG) {{\n        let kx = k4 + lane;\n        {loads}{steps}}}")
    };
    let bload = if f16 {
        "let w0 = wtexel(t, k4, 0u); let w1 = wtexel(t, k4, 1u); let w2 = wtexel(t, k4, 2u); let w3 = wtexel(t, k4, 3u);\n    return Bk(lo(w0), lo(w1), lo(w2), lo(w3), hi(w0), hi(w1), hi(w2), hi(w3));"
    } else {
        "let c = 2u * t;\n    return Bk(bitcast<vec4<f32>>(wtexel(c, k4, 0u)), bitcast<vec4<f32>>(wtexel(c, k4, 1u)), bitcast<vec4<f32>>(wtexel(c, k4, 2u)), bitcast<vec4<f32>>(wtexel(c, k4, 3u)),\n        bitcast<vec4<f32>>(wtexel(c + 1u, k4, 0u)), bitcast<vec4<f32>>(wtexel(c + 1u, k4, 1u)), bitcast<vec4<f32>>(wtexel(c + 1u, k4, 2u)), bitcast<vec4<f32>>(wtexel(c + 1u, k4, 3u)));"
    };
    let kernel = fill(
        "matmul_tex.wgsl",
        PORTABLE_TEX,
        &[
            ("TM", &format!("{tm}u")),
            ("SG", &format!("{sg}u")),
            ("WG", &wg.to_string()),
            (
                "LANE",
                if sg == 0 {
                    ""
                } else {
                    ", @builtin(subgroup_invocation_id) lane: u32"
                },
            ),
            ("BLOAD", bload),
            ("CHUNK", &chunk),
            ("FMA", &fma),
            ("STORE", &unrolled_epilogue(tm, 2, false)),
        ],
    )?;
    let weights = if f16 { Weights::F16Words } else { Weights::F32 };
    kernel_source(Io::texture(weights), &kernel)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::matmul::{tiled_fits, tiled_rows};

    #[test]
    fn coop_emulation_leaves_no_cooperative_matrix_operation() {
        for sg in [8, 32] {
            let src = coop_emulated_source(sg, sg == 8).unwrap();
            assert!(
                src.contains("fn emu_mma")
                    && src.matches("emu_mma(").count() == 5
                    && src.matches("emu_store(").count() == 5,
                "sg {sg}"
            );
            for op in [
                "coopLoad",
                "coopStore",
                "coopMultiplyAdd",
                "coop_mat",
                "wgpu_cooperative_matrix;",
                "&cs[",
            ] {
                assert!(
                    !src.lines()
                        .filter(|l| !l.trim_start().starts_with("//"))
                        .any(|l| l.contains(op)),
                    "sg {sg}: {op} left"
                );
            }
        }
    }

    #[test]
    fn unrolled_kernels_inline_the_activation_and_residual_once_per_column_group() {
        // lavapipe inlines every call before it drops dead code, so what the unrolled kernels
        // call per accumulator sets their build time: a bias add and a store each, the rest in
        // finish() per column group (the direct epilogue, for kernels with X and the residual
        // in textures, applies them per accumulator and drops the finishing loop).
        let none = ScratchReads::default();
        for (src, groups, accs) in [
            (subgroup_texture_source(4, 8, 5, 8, none), 4, 160),
            (subgroup_h16_texture_source(8, 5, 8, none), 4, 160),
            (subgroup_source(1, 8, 4, 64, false), 1, 32),
            (portable_tex_source(8, 8, 8, true), 2, 16),
            (portable_source(5, false), 1, 5),
        ] {
            let src = src.unwrap();
            let body = &src[src.find("fn main(").expect("a kernel")..];
            assert_eq!(body.matches("finish(").count(), groups);
            assert_eq!(body.matches("put(").count(), accs);
            assert_eq!(body.matches("+= bias").count(), accs);
            assert!(
                !body.contains("store(")
                    && !body.contains("act4(")
                    && !body.contains("act_res(")
                    && !body.contains("res_at(")
            );
        }
        // The direct epilogue: the activation and the residual per accumulator, no loop.
        let reads = ScratchReads {
            x: true,
            residual: true,
        };
        let src = subgroup_texture_source(2, 8, 2, 8, reads).unwrap();
        let body = &src[src.find("fn main(").expect("a kernel")..];
        let accs = 2 * 16;
        assert_eq!(
            [
                body.matches("act4(").count(),
                body.matches("res_at(").count(),
                body.matches("put(").count()
            ],
            [accs; 3]
        );
        assert!(!body.contains("finish("), "no loop reads Y back");
        assert!(
            src.contains("var rt: texture_storage_2d")
                && src.contains("return res_at_texture(batch, row, col4);")
                && src.contains("return load_x_texture(")
                && src.contains("var<uniform> p: Params;")
                && src.contains("@binding(11) var<uniform> p"),
            "X and the residual are read from their textures, the params after them"
        );
    }

    #[test]
    fn tiled_kernel_tiles_and_limits() {
        assert_eq!([1, 16, 17, 32, 33, 237].map(tiled_rows), [1, 1, 2, 2, 4, 4]);
        let src = tiled_source(2, true).unwrap();
        assert!(src.contains("const TR: u32 = 2u;") && src.contains("array<vec2<u32>>"));
        assert!(tiled_fits(&wgpu::Limits::default()));
        assert!(!tiled_fits(&wgpu::Limits::downlevel_defaults()));
        let src = splitk_source(5, true).unwrap();
        assert!(
            src.contains("const TM: u32 = 5u;")
                && src.contains("const RR: u32 = 4u;")
                && src.contains("array<vec2<u32>>")
        );
        assert!(splitk_source(2, false)
            .unwrap()
            .contains("const RR: u32 = 2u;"));
    }
}
