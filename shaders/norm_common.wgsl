// Shared by norm.wgsl and norm_sg.wgsl (prepended by the host): parameters and bindings.

struct Params {
    rows: u32, d: u32, x_off: u32, y_off: u32,
    ldx: u32, ldy: u32, eps: f32, g_off: u32,
    b_off: u32, _p0: u32, _p1: u32, _p2: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> gamma: array<f32>;
@group(0) @binding(2) var<storage, read> beta: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

override RMS: bool = false;
