// Shared math, prepended to every kernel that uses it.

// erf for f32: FreeBSD s_erff (Sun Microsystems, freely redistributable), max abs error ~1e-7.
fn erf_f32(x_in: f32) -> f32 {
    let ix = bitcast<u32>(x_in) & 0x7fffffffu;
    let x = abs(x_in);
    var y: f32;
    if (ix < 0x3f580000u) { // |x| < 0.84375
        if (ix < 0x31800000u) {
            return 0.125 * (8.0 * x_in + 1.0270333290e+00 * x_in);
        }
        let z = x_in * x_in;
        let r = 1.2837916613e-01 + z * (-3.2504209876e-01 + z * (-2.8481749818e-02 + z * (-5.7702702470e-03 + z * -2.3763017452e-05)));
        let s = 1.0 + z * (3.9791721106e-01 + z * (6.5022252500e-02 + z * (5.0813062117e-03 + z * (1.3249473704e-04 + z * -3.9602282413e-06))));
        return x_in + x_in * (r / s);
    }
    if (ix < 0x3fa00000u) { // |x| < 1.25
        let s = x - 1.0;
        let p = -2.3621185683e-03 + s * (4.1485610604e-01 + s * (-3.7220788002e-01 + s * (3.1834661961e-01 + s * (-1.1089469492e-01 + s * (3.5478305072e-02 + s * -2.1663755178e-03)))));
        let q = 1.0 + s * (1.0642088205e-01 + s * (5.4039794207e-01 + s * (7.1828655899e-02 + s * (1.2617121637e-01 + s * (1.3637083583e-02 + s * 1.1984500103e-02)))));
        y = 8.4506291151e-01 + p / q;
    } else if (ix < 0x40c00000u) { // |x| < 6
        let s = 1.0 / (x * x);
        var r: f32;
        var bs: f32;
        if (ix < 0x4036db6du) { // |x| < 1/0.35
            r = -9.8649440333e-03 + s * (-6.9385856390e-01 + s * (-1.0558626175e+01 + s * (-6.2375331879e+01 + s * (-1.6239666748e+02 + s * (-1.8460508728e+02 + s * (-8.1287437439e+01 + s * -9.8143291473e+00))))));
            bs = 1.0 + s * (1.9651271820e+01 + s * (1.3765776062e+02 + s * (4.3456588745e+02 + s * (6.4538726807e+02 + s * (4.2900814819e+02 + s * (1.0863500214e+02 + s * (6.5702495575e+00 + s * -6.0424413532e-02)))))));
        } else {
            r = -9.8649431020e-03 + s * (-7.9928326607e-01 + s * (-1.7757955551e+01 + s * (-1.6063638306e+02 + s * (-6.3756646729e+02 + s * (-1.0250950928e+03 + s * -4.8351919556e+02)))));
            bs = 1.0 + s * (3.0338060379e+01 + s * (3.2579251099e+02 + s * (1.5367296143e+03 + s * (3.1998581543e+03 + s * (2.5530502930e+03 + s * (4.7452853394e+02 + s * -2.2440952301e+01))))));
        }
        let z = bitcast<f32>(bitcast<u32>(x) & 0xffffe000u);
        y = 1.0 - exp(-z * z - 0.5625) * exp((z - x) * (z + x) + r / bs) / x;
    } else {
        y = 1.0;
    }
    return select(y, -y, x_in < 0.0);
}

// tanh with the argument clamped: some backends overflow exp inside tanh to NaN for large |x|.
fn tanh_safe(x: f32) -> f32 {
    return tanh(clamp(x, -10.0, 10.0));
}

// Activations by code: 0 none, 1 GELU (exact erf), 2 GELU (tanh form), 3 ReLU, 4 tanh.
fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return 0.5 * x * (1.0 + erf_f32(x * 0.70710678118654752)); }
        case 2u: { return 0.5 * x * (1.0 + tanh_safe(0.7978845608028654 * (x + 0.044715 * x * x * x))); }
        case 3u: { return max(x, 0.0); }
        case 4u: { return tanh_safe(x); }
        default: { return x; }
    }
}
