// Norm element type for rows whose width and offsets are multiples of 4: one vec4 (a quarter of
// the loads, which on CPU adapters cost more than the row's arithmetic).
alias E = vec4<f32>;
fn hsum(v: E) -> f32 { return dot(v, vec4<f32>(1.0)); }
