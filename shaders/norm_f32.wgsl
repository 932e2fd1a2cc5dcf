// Norm element type for rows of any width or alignment: one f32.
alias E = f32;
fn hsum(v: E) -> f32 { return v; }
