// Patch embedding helpers around a matmul.
// im2col: image (B, C, H, W) → (B·gh·gw, C·P·P) rows in PyTorch Conv2d weight order [c, kh, kw],
//   patch index row-major (p = row·gw + col), for a P×P stride-P conv.
// pixel_shuffle: 1×1-conv output (B, gh·gw, C·r·r) → image (B, C, gh·r, gw·r) with
//   out[b, c, r·h + i, r·w + j] = y[b, h·gw + w, c·r·r + i·r + j] (torch PixelShuffle(r)).

struct Params { b: u32, c: u32, gh: u32, gw: u32, ps: u32, src_off: u32, dst_off: u32, _p0: u32 }

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<uniform> p: Params;

@compute @workgroup_size(256)
fn im2col(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 256u;
    let kk = p.c * p.ps * p.ps;
    let total = p.b * p.gh * p.gw * kk;
    if (i >= total) { return; }
    let col = i % kk;
    let row = i / kk;
    let c = col / (p.ps * p.ps);
    let kh = (col / p.ps) % p.ps;
    let kw = col % p.ps;
    let pw = row % p.gw;
    let ph = (row / p.gw) % p.gh;
    let b = row / (p.gw * p.gh);
    let h = p.gh * p.ps;
    let w = p.gw * p.ps;
    dst[p.dst_off + i] = src[p.src_off + ((b * p.c + c) * h + ph * p.ps + kh) * w + pw * p.ps + kw];
}

@compute @workgroup_size(256)
fn pixel_shuffle(@builtin(global_invocation_id) gid: vec3<u32>) {
    let i = gid.x + gid.y * 65535u * 256u;
    let r = p.ps;
    let h = p.gh * r;
    let w = p.gw * r;
    let total = p.b * p.c * h * w;
    if (i >= total) { return; }
    let x = i % w;
    let yy = (i / w) % h;
    let c = (i / (w * h)) % p.c;
    let b = i / (w * h * p.c);
    let tok = (yy / r) * p.gw + x / r;
    let ch = c * r * r + (yy % r) * r + x % r;
    dst[p.dst_off + i] = src[p.src_off + (b * p.gh * p.gw + tok) * (p.c * r * r) + ch];
}
