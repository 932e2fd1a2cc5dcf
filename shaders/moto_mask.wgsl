// The Moto-GPT attention keep-mask (1 = may attend), exactly as MotoGPT.forward builds it,
// before the GPT's own causal triangle. Sequence: [cond (n_cond) | t steps of n_tok slots],
// slots per step: latent query + latent tokens (n_lat slots in all), then action queries.
// Key vector: cond keys 1 except padded language tokens; latent slots 1; action queries 0
// (nobody attends to an action query). Pre-trained: every row gets the key vector. Fine-tuned:
// cond rows see cond keys only; action-query rows see latent slots only when keep_latent = 1
// (MLMP = 0), other act rows get the key vector.

struct Params { n: u32, l: u32, n_cond: u32, n_tok: u32, n_lat: u32, finetuned: u32, keep_latent: u32, lang_off: u32 }

@group(0) @binding(0) var<storage, read> lang_keep: array<u32>;
@group(0) @binding(1) var<storage, read_write> mask: array<u32>;
@group(0) @binding(2) var<uniform> p: Params;

fn is_action(pos: u32) -> bool {
    return pos >= p.n_cond && (pos - p.n_cond) % p.n_tok >= p.n_lat;
}

@compute @workgroup_size(256)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let idx = gid.x + gid.y * 65535u * 256u;
    if (idx >= p.n * p.n) { return; }
    let i = idx / p.n;
    let j = idx % p.n;
    var key = 1u;
    if (j < p.l) { key = select(0u, 1u, lang_keep[p.lang_off + j] != 0u); }
    if (is_action(j)) { key = 0u; }
    var m = key;
    if (p.finetuned != 0u) {
        if (i < p.n_cond && j >= p.n_cond) { m = 0u; }
        if (is_action(i) && j >= p.n_cond && !is_action(j)) { m = p.keep_latent; }
    }
    mask[idx] = m;
}
