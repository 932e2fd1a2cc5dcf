// Shared by the attention kernels (prepended by the host): parameters and masking switches.
// Offsets and strides are in f32 elements; mask rows start at m_off + b·m_bs + i·m_ld. Key and
// value rows below kv_shared are a prefix every sequence shares, stored once, in sequence 0.

struct Params {
    nq: u32, nk: u32, d: u32, heads: u32,
    q_off: u32, q_ld: u32, q_bs: u32, k_off: u32,
    k_ld: u32, k_bs: u32, v_off: u32, v_ld: u32,
    v_bs: u32, o_off: u32, o_ld: u32, o_bs: u32,
    scale: f32, causal_off: i32, m_off: u32, m_ld: u32,
    m_bs: u32, pad_off: u32, pad_bs: u32, rel_nb: u32,
    rel_lut_off: u32, rel_center: i32, kv_shared: u32,
    // Texture rows (attention_tex_rows.wgsl): K's, V's and (where Q is in the same rows) Q's
    // first texel column and row.
    kt_col: u32, kt_row: u32, vt_col: u32, vt_row: u32, qt_col: u32, qt_row: u32,
    _p1: u32, _p2: u32, _p3: u32,
}

// Batch offset of key / value row j of sequence b (batch stride bs).
fn kv_batch(b: u32, j: u32, bs: u32) -> u32 {
    return select(b * bs, 0u, j < p.kv_shared);
}

override CAUSAL: bool = false;
override MASK: u32 = 0u; // 0 none, 1 additive f32, 2 keep u32
override PAD: bool = false;
override REL: bool = false;

// Whether query i (head h, batch b) may see key j (x: 1 or 0), and what is added to its score (y).
// (Every attention kernel calls it and binds mask, pad and rel alike.)
fn key_term(i: u32, j: u32, h: u32, b: u32, live: bool) -> vec2<f32> {
    var my_nk = p.nk;
    if (CAUSAL) { my_nk = u32(clamp(i32(i) + p.causal_off + 1, 0, i32(p.nk))); }
    var valid = j < my_nk && live;
    var add = 0.0;
    let mrow = p.m_off + b * p.m_bs + i * p.m_ld;
    if (PAD) { valid = valid && pad[p.pad_off + b * p.pad_bs + min(j, p.nk - 1u)] != 0u; }
    if (MASK == 2u) { valid = valid && mask[mrow + min(j, p.nk - 1u)] != 0u; }
    if (MASK == 1u) { add = bitcast<f32>(mask[mrow + min(j, p.nk - 1u)]); }
    if (REL) {
        let idx = i32(j) - i32(i) + p.rel_center;
        let bucket = bitcast<u32>(rel[p.rel_lut_off + u32(max(idx, 0))]);
        add += rel[bucket * p.heads + h];
    }
    return vec2<f32>(select(0.0, 1.0, valid), add);
}

