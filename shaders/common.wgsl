// Shared math, prepended to every kernel that uses it.

// GELU with the exact erf, 0.5·x·(1 + erf(x/√2)), without branches: from erfc(|x|/√2) by
// the Chebyshev fit of Numerical Recipes' erfcc (fractional error under 1.2e-7 for every
// argument), 0.5·x·erfc for x < 0 and 0.5·x·(2 − erfc) above, so both tails keep their
// relative accuracy. exp(−z²) is split as fdlibm's erff splits it, z² taken of z cut to 12
// bits (exact in f32). llvmpipe runs a vector's lanes through every branch any of them takes,
// and a matmul's outputs spread over all four ranges of fdlibm's erff (the kernel this
// replaced), so every branch cost every output.
fn gelu_erf(x: f32) -> f32 {
    let z = min(abs(x) * 0.70710678118654752, 10.0); // erfc(10) = 2e-45: past it, 0
    let t = 1.0 / (1.0 + 0.5 * z);
    let p = -1.26551223 + t * (1.00002368 + t * (0.37409196 + t * (0.09678418 + t * (-0.18628806 + t * (0.27886807 + t * (-1.13520398 + t * (1.48851587 + t * (-0.82215223 + t * 0.17087277))))))));
    let zh = bitcast<f32>(bitcast<u32>(z) & 0xfffff000u);
    let erfc = t * exp(p - zh * zh) * exp((zh - z) * (zh + z));
    // Below z = 0.5, 1 + erf(x/√2) from erf's Taylor series to z¹³ (the next term is under
    // 1e-9 of erf there), where 2 − erfc would carry erfc's rounding into a value near 1.
    let s = x * 0.70710678118654752;
    let q = s * s;
    let e = s * (1.1283791671 + q * (-0.3761263890 + q * (0.1128379167 + q * (-0.0268661706 + q * (0.0052239776 + q * (-0.0008548327 + q * 0.0001205533))))));
    let one_plus_erf = select(select(erfc, 2.0 - erfc, x >= 0.0), 1.0 + e, z < 0.5);
    return 0.5 * x * one_plus_erf;
}

// tanh with the argument clamped: some backends overflow exp inside tanh to NaN for large |x|.
fn tanh_safe(x: f32) -> f32 {
    return tanh(clamp(x, -10.0, 10.0));
}

// Activations by code: 0 none, 1 GELU (exact erf), 2 GELU (tanh form), 3 ReLU, 4 tanh.
fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return gelu_erf(x); }
        case 2u: { return 0.5 * x * (1.0 + tanh_safe(0.7978845608028654 * (x + 0.044715 * x * x * x))); }
        case 3u: { return max(x, 0.0); }
        case 4u: { return tanh_safe(x); }
        default: { return x; }
    }
}
