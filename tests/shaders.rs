//! Every WGSL file in shaders/ parses and validates with naga (no adapter needed).

use std::collections::BTreeSet;

#[test]
fn every_shader_parses_and_validates() {
    let sources = moto::ops::all_shader_sources();
    let mut seen = BTreeSet::new();
    for (name, src) in &sources {
        seen.insert(name.split(' ').next().unwrap_or(name).to_string());
        let module = naga::front::wgsl::parse_str(src).unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    }
    // No kernel file may escape validation: the *common.wgsl files and attention_vec4_rows.wgsl are
    // prepended to others and matmul_texel.wgsl is spliced into the texture-weight matmuls;
    // peak.wgsl is the benchmark probe and validated here too.
    let peak = include_str!("../shaders/peak.wgsl");
    let m = naga::front::wgsl::parse_str(peak).expect("peak.wgsl parses");
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all()).validate(&m).expect("peak.wgsl validates");
    seen.insert("peak.wgsl".into());
    seen.insert("common.wgsl".into());
    seen.insert("matmul_common.wgsl".into());
    assert!(sources.iter().any(|(n, s)| n.contains("texture") && s.contains("fn wtexel")), "matmul_texel.wgsl is validated in a texture variant");
    seen.insert("matmul_texel.wgsl".into());
    seen.insert("attention_common.wgsl".into());
    seen.insert("attention_vec4_rows.wgsl".into());
    seen.insert("norm_common.wgsl".into());
    seen.insert("norm_f32.wgsl".into());
    seen.insert("norm_vec4.wgsl".into());
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for entry in std::fs::read_dir(dir).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().to_string();
        if name.ends_with(".wgsl") {
            assert!(seen.contains(&name), "shaders/{name} is not covered by the validation test");
        }
    }
}
