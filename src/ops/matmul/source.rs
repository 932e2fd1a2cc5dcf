//! Kernel sources: the WGSL files of shaders/ with their unrolled bodies generated for a
//! subgroup size, row tile and column groups, and their f16-weight, texture-weight, X-texture
//! and direct-epilogue variants.

use crate::ops::COMMON;

const MATMUL_COMMON: &str = include_str!("../../../shaders/matmul_common.wgsl");

const PORTABLE: &str = include_str!("../../../shaders/matmul.wgsl");

const SUBGROUP: &str = include_str!("../../../shaders/matmul_sg.wgsl");

const SUBGROUP_H8: &str = include_str!("../../../shaders/matmul_sg_h8.wgsl");

const SUBGROUP_H16: &str = include_str!("../../../shaders/matmul_sg_h16.wgsl");

const PORTABLE_TEX: &str = include_str!("../../../shaders/matmul_tex.wgsl");

const TILED: &str = include_str!("../../../shaders/matmul_tiled.wgsl");

const SPLITK: &str = include_str!("../../../shaders/matmul_splitk.wgsl");

const COOP: &str = include_str!("../../../shaders/matmul_coop.wgsl");

const TEXEL: &str = include_str!("../../../shaders/matmul_texel.wgsl");

/// The texel fetch of matmul_texel.wgsl for the texture layout of f16 or f32 weights (their
/// block width and padding rows, from matmul::TexLayout).
fn texel(f16: bool) -> String {
    let shift = super::weight::tex_block(f16).trailing_zeros();
    TEXEL
        .replace(
            "const TB_SHIFT: u32 = 4u;",
            &format!("const TB_SHIFT: u32 = {shift}u;"),
        )
        .replace(
            "const BLOCK_PAD: u32 = 1u;",
            &format!(
                "const BLOCK_PAD: u32 = {}u;",
                super::weight::TEX_BLOCK_PAD_ROWS
            ),
        )
}

const PARAMS_BINDING: &str = "@group(0) @binding(8) var<uniform> p: Params;";

/// A buffer-weight kernel's full text: the shared helpers, then `src`, turned into its f16-weight
/// variant with `f16`.
fn buffer_weight_source(src: String, f16: bool) -> String {
    format!("{COMMON}\n{}", if f16 { f16_variant(&src) } else { src })
}

/// Turns f32 kernel text into the f16-weight variant.
fn f16_variant(src: &str) -> String {
    src.replace(
        "var<storage, read> b: array<vec4<f32>>; // B_DECL",
        "var<storage, read> b: array<vec2<u32>>; // B_DECL",
    )
    .replace(
        "return b[i]; // B_LOAD",
        "let w = b[i]; return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y)); // B_LOAD",
    )
}

/// Source of the portable kernel with `tm` rows per invocation, its row loop unrolled.
pub fn portable_source(tm: u32, f16: bool) -> String {
    let fma: String = (0..tm)
        .map(|r| format!("{{ let a = load_x(xb, row0 + {r}u, k4); acc[{r}] = fma(vec4<f32>(a.x), b0, fma(vec4<f32>(a.y), b1, fma(vec4<f32>(a.z), b2, fma(vec4<f32>(a.w), b3, acc[{r}])))); }}\n        "))
        .collect();
    let store = unrolled_epilogue(tm, 1);
    let s = format!(
        "{MATMUL_COMMON}\n{}",
        PORTABLE
            .replace("const TM: u32 = 8u;", &format!("const TM: u32 = {tm}u;"))
            .replace("//@FMA", &fma)
            .replace("//@STORE", &store)
    );
    buffer_weight_source(s, f16)
}

/// Source of the tiled kernel with `tr` rows per invocation (tiles of 16·tr rows).
pub fn tiled_source(tr: u32, f16: bool) -> String {
    let s = format!(
        "{MATMUL_COMMON}\n{}",
        TILED.replace("const TR: u32 = 4u;", &format!("const TR: u32 = {tr}u;"))
    );
    buffer_weight_source(s, f16)
}

/// Source of the split-K kernel with `tm` rows per workgroup.
pub fn splitk_source(tm: u32, f16: bool) -> String {
    let body = SPLITK
        .replace("const TM: u32 = 8u;", &format!("const TM: u32 = {tm}u;"))
        .replace(
            "const RR: u32 = 4u;",
            &format!("const RR: u32 = {}u;", tm.min(4)),
        );
    let s = format!("{MATMUL_COMMON}\n{body}");
    buffer_weight_source(s, f16)
}

/// Source of the cooperative-matrix kernel for subgroup size `sg`: the `enable` directives must
/// open the module, before the shared helpers.
pub fn coop_source(sg: u32, f16: bool) -> String {
    let body = COOP.replace("const SG: u32 = 32u;", &format!("const SG: u32 = {sg}u;"));
    format!(
        "enable f16;\nenable wgpu_cooperative_matrix;\n{}",
        buffer_weight_source(format!("{MATMUL_COMMON}\n{body}"), f16)
    )
}

/// [`coop_source`] with its cooperative-matrix operations done by plain loads and FMAs, for
/// adapters without them (the tests on lavapipe): every other line of the kernel (tile loads,
/// f16 staging, fragment offsets, the staged epilogue) runs as written. A fragment becomes the
/// 256 / `sg` elements a lane owns (element l + sg·j); a loaded A or B fragment becomes its
/// offset in workgroup memory, read when it is multiplied, which the stage's barriers make
/// the same values. The rewrite follows matmul_coop.wgsl's lines (a unit test checks that no
/// cooperative-matrix operation is left).
pub fn coop_emulated_source(sg: u32, f16: bool) -> String {
    let src = coop_source(sg, f16).replace("enable wgpu_cooperative_matrix;\n", "");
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
    out
}

/// Source of the subgroup kernel (one column group per lane) for subgroup size `sg` and `rpl`
/// rows loaded per lane (row tile TM = sg·rpl).
pub fn subgroup_source(sg: u32, rpl: u32, wg: u32, f16: bool) -> String {
    let src = subgroup_groups_source(sg, rpl, wg, 1);
    buffer_weight_source(src, f16)
}

/// Source of the subgroup kernel with four column groups per lane (matmul_sg.wgsl; dispatched
/// as "matmul_sg4") reading f32 weights from a texture.
pub fn subgroup4_texture_source(sg: u32, rpl: u32, wg: u32) -> String {
    f32_texture_variant(&format!(
        "{COMMON}\n{}",
        subgroup_groups_source(sg, rpl, wg, 4)
    ))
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
fn group_bodies(sg: u32, rpl: u32, groups: usize) -> (String, String, String) {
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
    (load, fma, unrolled_epilogue(sg * rpl, groups))
}

/// The epilogue of a kernel whose `rows` × `groups` accumulators (ACC, at vec4 columns COL of
/// rows row0 + r) are unrolled: the bias added and Y stored per accumulator, then the
/// activation and the residual applied to Y in a loop over the rows (matmul_common.wgsl:
/// `finish`), so that their code is inlined once per column group, not per accumulator.
/// lavapipe inlines every call before it drops the dead ones: with store() per accumulator, a
/// 40-row matmul_sg4 took 5–7 s to build and about 20 s more to compile; see BENCHMARKS.md.
fn unrolled_epilogue(rows: u32, groups: usize) -> String {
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
    format!(
        "if (p.has_bias != 0u) {{\n        {biases}{}}}\n    \
         {DIRECT}if (ACT != 0u || p.relu != 0u) {{ {acts}}}\n    {DIRECT}if (p.has_res != 0u) {{ {res}}}\n    \
         {}if ({FINISH}) {{\n        for (var r = 0u; r < {rows}u; r++) {{ {finish}}}\n    }}",
        each(&|r, g| format!("{}[{r}] += bias{g}; ", ACC[g])),
        each(&|r, g| format!("put(batch, row0 + {r}u, {}, {}[{r}]); ", COL[g], ACC[g])),
    )
}

/// Markers of [`unrolled_epilogue`] that [`direct_epilogue_variant`] switches: two
/// commented-out lines applying the activation and adding the residual to every accumulator
/// before it is stored, and the condition of the loop that otherwise reads Y back to do so.
const DIRECT: &str = "//@DIRECT ";

const FINISH: &str = "ACT != 0u || p.relu != 0u || p.has_res != 0u /*@FINISH*/";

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

/// Source of the f32-weight subgroup kernel (matmul_sg.wgsl) with `groups` column groups per
/// lane, for subgroup size `sg`, `rpl` rows loaded per lane and workgroups of `wg` invocations.
fn subgroup_groups_source(sg: u32, rpl: u32, wg: u32, groups: usize) -> String {
    let (cols, acc, bload) = column_group_bodies(groups);
    let kernel = SUBGROUP
        .replace("//@COLS", &cols)
        .replace("//@ACC", &acc)
        .replace("//@BLOAD", &bload);
    fill_generated(&format!("{MATMUL_COMMON}\n{kernel}"), sg, rpl, groups)
        .replace("@workgroup_size(64)", &format!("@workgroup_size({wg})"))
}

fn fill_generated(src: &str, sg: u32, rpl: u32, groups: usize) -> String {
    let (load, fma, store) = group_bodies(sg, rpl, groups);
    src.replace("const SG: u32 = 8u;", &format!("const SG: u32 = {sg}u;"))
        .replace("const RPL: u32 = 4u;", &format!("const RPL: u32 = {rpl}u;"))
        .replace("//@LOAD", &load)
        .replace("//@FMA", &fma)
        .replace("//@STORE", &store)
}

/// Source of the subgroup kernel with two column groups per lane (matmul_sg.wgsl; dispatched as
/// "matmul_sg2").
pub fn subgroup2_source(sg: u32, rpl: u32, wg: u32, f16: bool) -> String {
    let src = subgroup_groups_source(sg, rpl, wg, 2);
    buffer_weight_source(src, f16)
}

/// Source of a kernel that reads f16 weights as vec4<u32> words (8 halves per 16-byte load):
/// matmul_common.wgsl with B declared that way (with `tex`, the texture `bt` instead) and the
/// `lo` / `hi` unpack helpers, then `kernel` with `groups` column groups per lane, for
/// workgroups of `wg` invocations.
fn packed_f16_source(kernel: &str, sg: u32, rpl: u32, wg: u32, groups: usize, tex: bool) -> String {
    let src = fill_generated(
        &format!("{}\n{kernel}", f16_words_common(tex)),
        sg,
        rpl,
        groups,
    )
    .replace("@workgroup_size(64)", &format!("@workgroup_size({wg})"));
    format!("{COMMON}\n{src}")
}

/// matmul_common.wgsl for kernels that read f16 weights as words of 8 halves: B declared as
/// array<vec4<u32>> (or, with `tex`, the texture `bt` at binding 8 and the params at 9), and
/// the lo / hi unpack helpers.
fn f16_words_common(tex: bool) -> String {
    const UNPACK: &str = "// Words of 8 halves: columns 0-3 (lo) and 4-7 (hi), widened to f32.\n\
fn lo(w: vec4<u32>) -> vec4<f32> { return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y)); }\n\
fn hi(w: vec4<u32>) -> vec4<f32> { return vec4<f32>(unpack2x16float(w.z), unpack2x16float(w.w)); }\n";
    let mut common = MATMUL_COMMON
        .replace(
            "var<storage, read> b: array<vec4<f32>>; // B_DECL",
            "var<storage, read> b: array<vec4<u32>>; // B_DECL",
        )
        .replace(
            "return b[i]; // B_LOAD",
            "return vec4<f32>(f32(i)); // B_LOAD: unused, the kernel loads B itself",
        );
    if tex {
        common = common.replace(PARAMS_BINDING, &texel(true));
    }
    format!("{common}\n{UNPACK}")
}

/// `src` (a portable or subgroup f32-weight kernel) reading its weight from the texture `bt`
/// (binding 8, params at 9) instead of the buffer.
pub(super) fn f32_texture_variant(src: &str) -> String {
    src.replace(PARAMS_BINDING, &texel(false)).replace(
        "return load_b(i); // BK_LOAD",
        "return bitcast<vec4<f32>>(wtexel(c, k4, j)); // BK_LOAD",
    )
}

/// `src` (a subgroup kernel reading its weight from a texture) loading X rows from the scratch
/// texture `xt` (binding 9, params at 10) that `pack_x` fills (a
/// queue copy or pack_x.wgsl), instead of the buffer.
pub fn x_texture_variant(src: &str) -> String {
    const TEX_PARAMS: &str = "@group(0) @binding(9) var<uniform> p: Params;";
    const XT: &str = "@group(0) @binding(9) var xt: texture_storage_2d<rgba32uint, read>;\n@group(0) @binding(10) var<uniform> p: Params;";
    const LOAD_X: &str = "fn load_x(base: u32, row_in: u32, k4: u32) -> vec4<f32> {\n    let row = min(row_in, p.m - 1u); // rows past M compute values that are never stored\n    return bitcast<vec4<f32>>(textureLoad(xt, vec2<u32>(k4, row)));\n}";
    replace_fn(src, "load_x", LOAD_X).replace(TEX_PARAMS, XT)
}

/// `src` with the WGSL function `name` (its definition up to the first line that is a lone
/// `}`) replaced by `def`.
fn replace_fn(src: &str, name: &str, def: &str) -> String {
    let start = src
        .find(&format!("fn {name}("))
        .unwrap_or_else(|| panic!("the source defines {name}"));
    let end = start
        + src[start..]
            .find("\n}")
            .unwrap_or_else(|| panic!("{name} ends"))
        + 2;
    format!("{}{def}{}", &src[..start], &src[end..])
}

/// `src` (an [`x_texture_variant`]) with the epilogue applied to the accumulators before they are
/// stored, the residual read from the scratch texture `rt` (binding 10, params at 11) that
/// `pack_residual` fills (without a residual another texture is
/// bound there, unread). The unrolled epilogue otherwise stores Y, then reads it back and the
/// residual in a loop over the rows (`finish`): two buffer loads per output, which lavapipe runs a
/// lane and a word at a time. Inlined per accumulator instead, the residual loads read from a
/// buffer made lavapipe compile for many seconds (40-row tiles, see unrolled_epilogue); from a
/// texture a load is one texel fetch, and the row tiles where X is a texture hold 32 accumulators
/// per lane. Cold weights, one process, alternating (BENCHMARKS.md, twenty-second set): with a
/// residual 197×1024×1024 45.8 → 55.7 GFLOP/s, 403×768×768 47.9 → 58.8, 403×3072×768 36.4 → 56.7,
/// about the speed without one.
pub fn direct_epilogue_variant(src: &str) -> String {
    const XT_PARAMS: &str = "@group(0) @binding(10) var<uniform> p: Params;";
    const RT: &str = "@group(0) @binding(10) var rt: texture_storage_2d<rgba32uint, read>;\n@group(0) @binding(11) var<uniform> p: Params;";
    const RES_AT: &str = "fn res_at(batch: u32, row: u32, col4: u32) -> vec4<f32> {\n    return bitcast<vec4<f32>>(textureLoad(rt, vec2<u32>(min(col4, p.np4 - 1u), min(row, p.m - 1u))));\n}";
    replace_fn(src, "res_at", RES_AT)
        .replace(XT_PARAMS, RT)
        .replace(DIRECT, "")
        .replace(FINISH, "false")
}

/// Source of the small-M kernel for texture weights (matmul_tex.wgsl), f16 or f32, with `tm`
/// rows per invocation for workgroups of `wg` invocations; `sg` (the subgroup size, 0 without
/// subgroups) sets the chunk of k4 steps whose X values the lanes load once and broadcast.
pub fn portable_tex_source(tm: u32, wg: u32, sg: u32, f16: bool) -> String {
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
    let store = unrolled_epilogue(tm, 2);
    let kernel = PORTABLE_TEX
        .replace("const TM: u32 = 8u;", &format!("const TM: u32 = {tm}u;"))
        .replace("const SG: u32 = 8u;", &format!("const SG: u32 = {sg}u;"))
        .replace("@workgroup_size(8)", &format!("@workgroup_size({wg})"))
        .replace(
            "/*@LANE*/",
            if sg == 0 {
                ""
            } else {
                ", @builtin(subgroup_invocation_id) lane: u32"
            },
        )
        .replace("//@BLOAD", bload)
        .replace("//@CHUNK", &chunk)
        .replace("//@FMA", &fma)
        .replace("//@STORE", &store);
    let common = if f16 {
        f16_words_common(true)
    } else {
        MATMUL_COMMON.replace(PARAMS_BINDING, &texel(false))
    };
    format!("{COMMON}\n{common}\n{kernel}")
}

/// Source of the f16-weight kernel with 8 columns per lane (matmul_sg_h8.wgsl) for workgroups
/// of `wg` invocations.
pub fn subgroup_h8_source(sg: u32, rpl: u32, wg: u32) -> String {
    packed_f16_source(SUBGROUP_H8, sg, rpl, wg, 2, false)
}

/// [`subgroup_h8_source`] reading a texture weight (binding 8, params at 9): a lane's texel per
/// k row holds its 8 columns.
pub fn subgroup_h8_texture_source(sg: u32, rpl: u32, wg: u32) -> String {
    let kernel = SUBGROUP_H8.replace(
        "return b[bo + j * np8]; // W_LOAD",
        "return wtexel(qc, k4, j); // TEX_LOAD",
    );
    packed_f16_source(&kernel, sg, rpl, wg, 2, true)
}

/// Source of the f16-weight kernel with 16 columns per lane (matmul_sg_h16.wgsl) for workgroups
/// of `wg` invocations; with `tex` it reads a texture weight (binding 8, params at 9).
pub fn subgroup_h16_source(sg: u32, rpl: u32, wg: u32, tex: bool) -> String {
    if !tex {
        return packed_f16_source(SUBGROUP_H16, sg, rpl, wg, 4, false);
    }
    let kernel = SUBGROUP_H16.replace(
        "return b[bo + h + j * np8]; // W_LOAD",
        "return wtexel(2u * qc + h, k4, j); // TEX_LOAD",
    );
    packed_f16_source(&kernel, sg, rpl, wg, 4, true)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::matmul::{tiled_fits, tiled_rows};

    #[test]
    fn coop_emulation_leaves_no_cooperative_matrix_operation() {
        for sg in [8, 32] {
            let src = coop_emulated_source(sg, sg == 8);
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
        // call per accumulator sets their build time (BENCHMARKS.md, nineteenth set): a bias add
        // and a store each, the rest in finish() per column group (the direct lines commented
        // out; direct_epilogue_variant, for kernels with X and the residual in textures, turns
        // them on and drops the finishing loop).
        for (src, groups, accs) in [
            (subgroup4_texture_source(8, 5, 8), 4, 160),
            (subgroup_h16_source(8, 5, 8, true), 4, 160),
            (subgroup_source(8, 4, 64, false), 1, 32),
            (portable_tex_source(8, 8, 8, true), 2, 16),
            (portable_source(5, false), 1, 5),
        ] {
            let body: String = src[src.find("fn main(").expect("a kernel")..]
                .lines()
                .filter(|l| !l.trim_start().starts_with("//@DIRECT"))
                .collect::<Vec<_>>()
                .join("\n");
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
        let src = direct_epilogue_variant(&x_texture_variant(&f32_texture_variant(
            &subgroup2_source(8, 2, 8, false),
        )));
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
        assert!(
            !body.contains("finish(") || body.contains("if (false)"),
            "no loop reads Y back"
        );
        assert!(
            src.contains("var rt: texture_storage_2d") && !src.contains("res4["),
            "the residual is read from its texture"
        );
    }

    #[test]
    fn tiled_kernel_tiles_and_limits() {
        assert_eq!([1, 16, 17, 32, 33, 237].map(tiled_rows), [1, 1, 2, 2, 4, 4]);
        let src = tiled_source(2, true);
        assert!(src.contains("const TR: u32 = 2u;") && src.contains("array<vec2<u32>>"));
        assert!(tiled_fits(&wgpu::Limits::default()));
        assert!(!tiled_fits(&wgpu::Limits::downlevel_defaults()));
        let src = splitk_source(5, true);
        assert!(
            src.contains("const TM: u32 = 5u;")
                && src.contains("const RR: u32 = 4u;")
                && src.contains("array<vec2<u32>>")
        );
        assert!(splitk_source(2, false).contains("const RR: u32 = 2u;"));
    }
}
