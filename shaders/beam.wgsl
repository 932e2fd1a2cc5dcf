// One position of beam search or sampling, in one workgroup, so a whole latent step stays in
// one submission: per beam row, log_softmax(logits) (sampling first divides by the temperature
// and applies the official top-k / top-p filter), plus the beam's score; then K candidates from
// the rows·C flat scores: the K best (ties → lowest flat index), or K draws without
// replacement proportional to exp(score), sorted by score. Writes each new beam's score, token
// (flat % C), parent beam (flat / C) and its id history (the parent's with the token at `pos`).

const WG: u32 = 256u;
const MAX_K: u32 = 256u;

struct Params {
    rows: u32, c: u32, k: u32, pos: u32,
    hist_len: u32, top_k: u32, seed_lo: u32, seed_hi: u32,
    stream: u32, inv_temp: f32, top_p: f32, _p0: u32,
}

@group(0) @binding(0) var<storage, read> logits: array<f32>;     // (rows, C)
@group(0) @binding(1) var<storage, read> scores_in: array<f32>;  // (rows)
@group(0) @binding(2) var<storage, read> hist_in: array<u32>;    // (rows, hist_len)
@group(0) @binding(3) var<storage, read_write> cand: array<f32>; // (2·rows·C): scores, taken flags
@group(0) @binding(4) var<storage, read_write> scores_out: array<f32>; // (K)
@group(0) @binding(5) var<storage, read_write> hist_out: array<u32>;   // (K, hist_len)
@group(0) @binding(6) var<storage, read_write> tok: array<u32>;        // (K)
@group(0) @binding(7) var<storage, read_write> parent: array<u32>;     // (K)
@group(0) @binding(8) var<uniform> p: Params;

override SAMPLE: bool = false;

var<workgroup> red_v: array<f32, WG>;
var<workgroup> red_i: array<u32, WG>;
var<workgroup> pick_v: array<f32, MAX_K>;
var<workgroup> pick_i: array<u32, MAX_K>;
var<workgroup> found: u32;

const NEG_INF: f32 = -3.4028234663852886e38; // stands for -inf: WGSL may assume no infinities
const NONE: u32 = 0xffffffffu;

// (v, i) sorts before (w, j): larger score first, lower index on ties.
fn before(v: f32, i: u32, w: f32, j: u32) -> bool {
    return v > w || (v == w && i < j);
}

fn pcg(v: u32) -> u32 {
    let s = v * 747796405u + 2891336453u;
    let w = ((s >> ((s >> 28u) + 4u)) ^ s) * 277803737u;
    return (w >> 22u) ^ w;
}

// Uniform in [0, 1) for draw `d` of this dispatch's stream.
fn rand01(d: u32) -> f32 {
    let h = pcg(pcg(pcg(pcg(p.seed_lo) ^ p.seed_hi) ^ p.stream) ^ d);
    return f32(h >> 8u) / 16777216.0;
}

// Official top_k_top_p_filtering of row r (already scaled), in place in cand.
fn filter_row(r: u32) {
    let o = r * p.c;
    if (p.top_k > 0u && p.top_k < p.c) {
        // Keep v iff fewer than top_k values are strictly larger (v >= the k-th largest).
        var kth = 3.4028234663852886e38;
        for (var i = 0u; i < p.c; i++) {
            let v = cand[o + i];
            var gt = 0u;
            for (var j = 0u; j < p.c; j++) { if (cand[o + j] > v) { gt++; } }
            if (gt < p.top_k) { kth = min(kth, v); }
        }
        for (var i = 0u; i < p.c; i++) { if (cand[o + i] < kth) { cand[o + i] = NEG_INF; } }
    }
    if (p.top_p < 1.0) {
        var m = NEG_INF;
        for (var i = 0u; i < p.c; i++) { m = max(m, cand[o + i]); }
        var s = 0.0;
        for (var i = 0u; i < p.c; i++) { s += exp(cand[o + i] - m); }
        // Sorted descending, a value is removed when the probability mass strictly before it
        // exceeds top_p (the official mask shifted right: the first value always stays). The
        // kept set is a prefix of the order: find its last element, then cut after it.
        var last_v = 3.4028234663852886e38;
        var last_i = 0u;
        for (var i = 0u; i < p.c; i++) {
            let v = cand[o + i];
            var mass = 0.0;
            for (var j = 0u; j < p.c; j++) {
                if (before(cand[o + j], j, v, i)) { mass += exp(cand[o + j] - m) / s; }
            }
            if (mass <= p.top_p && before(last_v, last_i, v, i)) { last_v = v; last_i = i; }
        }
        for (var i = 0u; i < p.c; i++) {
            if (before(last_v, last_i, cand[o + i], i)) { cand[o + i] = NEG_INF; }
        }
    }
}

// cand[row] = log(softmax(row)) + score of the row's beam (f32, as torch: underflow → "-inf").
fn score_row(r: u32) {
    let o = r * p.c;
    for (var i = 0u; i < p.c; i++) {
        var v = logits[o + i];
        if (SAMPLE) { v *= p.inv_temp; }
        cand[o + i] = v;
    }
    if (SAMPLE) { filter_row(r); }
    var m = NEG_INF;
    for (var i = 0u; i < p.c; i++) { m = max(m, cand[o + i]); }
    var s = 0.0;
    for (var i = 0u; i < p.c; i++) { s += exp(cand[o + i] - m); }
    for (var i = 0u; i < p.c; i++) {
        let e = exp(cand[o + i] - m) / s;
        cand[o + i] = select(NEG_INF, log(e) + scores_in[r], e > 0.0);
    }
}

@compute @workgroup_size(256)
fn main(@builtin(local_invocation_id) lid3: vec3<u32>) {
    let lid = lid3.x;
    let n = p.rows * p.c;
    for (var r = lid; r < p.rows; r += WG) { score_row(r); }
    for (var i = lid; i < n; i += WG) { cand[n + i] = 0.0; }
    storageBarrier();
    workgroupBarrier();
    for (var t = 0u; t < p.k; t++) {
        if (SAMPLE) {
            // Weighted draw without replacement: the first flat index whose running weight
            // passes u·total; contiguous chunks per invocation keep the index order.
            let chunk = (n + WG - 1u) / WG;
            let lo = lid * chunk;
            var part = 0.0;
            for (var i = lo; i < min(lo + chunk, n); i++) {
                if (cand[n + i] == 0.0 && cand[i] > NEG_INF) { part += exp(cand[i]); }
            }
            red_v[lid] = part;
            workgroupBarrier();
            if (lid == 0u) {
                var total = 0.0;
                for (var j = 0u; j < WG; j++) { total += red_v[j]; }
                var pick = NONE;
                if (total > 0.0) {
                    var rem = rand01(t) * total;
                    for (var j = 0u; j < WG && pick == NONE; j++) {
                        if (rem < red_v[j]) {
                            for (var i = j * chunk; i < min(j * chunk + chunk, n); i++) {
                                if (cand[n + i] == 0.0 && cand[i] > NEG_INF) {
                                    let w = exp(cand[i]);
                                    if (rem < w) { pick = i; break; }
                                    rem -= w;
                                }
                            }
                        } else {
                            rem -= red_v[j];
                        }
                    }
                    if (pick == NONE) { // rounding: the last index with weight
                        for (var i = n; i > 0u; i--) {
                            if (cand[n + i - 1u] == 0.0 && cand[i - 1u] > NEG_INF) { pick = i - 1u; break; }
                        }
                    }
                }
                found = pick;
            }
            workgroupBarrier();
        }
        // Beam search, or a draw that found no weight left (torch would refuse): the best
        // candidate not taken yet.
        let drawn = workgroupUniformLoad(&found);
        if (!SAMPLE || drawn == NONE) {
            var bv = NEG_INF;
            var bi = NONE;
            for (var i = lid; i < n; i += WG) {
                if (cand[n + i] == 0.0 && before(cand[i], i, bv, bi)) { bv = cand[i]; bi = i; }
            }
            red_v[lid] = bv;
            red_i[lid] = bi;
            workgroupBarrier();
            for (var st = WG / 2u; st > 0u; st >>= 1u) {
                if (lid < st && before(red_v[lid + st], red_i[lid + st], red_v[lid], red_i[lid])) {
                    red_v[lid] = red_v[lid + st];
                    red_i[lid] = red_i[lid + st];
                }
                workgroupBarrier();
            }
            if (lid == 0u) { found = red_i[0]; }
            workgroupBarrier();
        }
        if (lid == 0u) {
            let i = min(found, n - 1u);
            pick_v[t] = cand[i];
            pick_i[t] = i;
            cand[n + i] = 1.0;
        }
        storageBarrier();
        workgroupBarrier();
    }
    // Rank the picks (draws come unordered), then write the new beams.
    for (var t = lid; t < p.k; t += WG) {
        var rank = 0u;
        for (var u = 0u; u < p.k; u++) {
            if (before(pick_v[u], pick_i[u], pick_v[t], pick_i[t])) { rank++; }
        }
        let i = pick_i[t];
        let src_beam = i / p.c;
        scores_out[rank] = pick_v[t];
        tok[rank] = i % p.c;
        parent[rank] = src_beam;
        for (var h = 0u; h < p.hist_len; h++) {
            hist_out[rank * p.hist_len + h] = select(hist_in[src_beam * p.hist_len + h], i % p.c, h == p.pos);
        }
    }
}
