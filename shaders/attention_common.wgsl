// Shared by the attention kernels (prepended by the host): parameters and masking switches.
// Offsets and strides are in f32 elements; mask rows start at m_off + b·m_bs + i·m_ld.

struct Params {
    nq: u32, nk: u32, d: u32, heads: u32,
    q_off: u32, q_ld: u32, q_bs: u32, k_off: u32,
    k_ld: u32, k_bs: u32, v_off: u32, v_ld: u32,
    v_bs: u32, o_off: u32, o_ld: u32, o_bs: u32,
    scale: f32, causal_off: i32, m_off: u32, m_ld: u32,
    m_bs: u32, pad_off: u32, pad_bs: u32, rel_nb: u32,
    rel_lut_off: u32, rel_center: i32, _p0: u32, _p1: u32,
}

override CAUSAL: bool = false;
override MASK: u32 = 0u; // 0 none, 1 additive f32, 2 keep u32
override PAD: bool = false;
override REL: bool = false;
