//! Every WGSL file in shaders/ parses and validates with naga (no adapter needed).

use std::collections::BTreeSet;

#[test]
fn every_shader_parses_and_validates() {
    let sources = moto::ops::all_shader_sources().unwrap();
    let mut seen = BTreeSet::new();
    for (name, src) in &sources {
        seen.insert(name.split(' ').next().unwrap_or(name).to_string());
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    }
    // No kernel file may escape validation: the *common.wgsl files, workgroup_sum.wgsl, attention_vec4_rows.wgsl and
    // attention_tex_rows.wgsl are prepended to others and matmul_texel.wgsl is spliced into the texture-weight matmuls;
    // peak.wgsl is the benchmark probe and validated here too, at each shape the host
    // generates (CHAINS chains of DEPTH FMAs each in the loop).
    for (src, fmas) in moto::bench::PEAK_SHAPES
        .iter()
        .map(|&(c, d)| (moto::bench::peak_source(c, d).unwrap(), c * d))
    {
        let m = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("peak.wgsl: {}", e.emit_to_string(&src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&m)
        .expect("peak.wgsl validates");
        assert_eq!(src.matches("fma(").count(), fmas, "{src}");
    }
    seen.insert("peak.wgsl".into());
    seen.insert("common.wgsl".into());
    seen.insert("matmul_common.wgsl".into());
    assert!(
        sources
            .iter()
            .any(|(n, s)| n.contains("texture") && s.contains("fn wtexel")),
        "matmul_texel.wgsl is validated in a texture variant"
    );
    seen.insert("matmul_texel.wgsl".into());
    // matmul_xt.wgsl and matmul_rt.wgsl are put into the texture-weight kernels that read X
    // and the residual from scratch textures.
    for (file, decl) in [
        ("matmul_xt.wgsl", "var xt: texture_storage_2d"),
        ("matmul_rt.wgsl", "var rt: texture_storage_2d"),
    ] {
        assert!(
            sources.iter().any(|(_, s)| s.contains(decl)),
            "{file} is validated in a kernel"
        );
        seen.insert(file.into());
    }
    seen.insert("attention_common.wgsl".into());
    seen.insert("attention_vec4_rows.wgsl".into());
    assert!(sources.iter().any(|(n, s)| n.starts_with("attention_sg") && s.contains("var kt: texture_storage_2d")), "attention_tex_rows.wgsl is validated in the subgroup attention");
    seen.insert("attention_tex_rows.wgsl".into());
    seen.insert("norm_common.wgsl".into());
    seen.insert("norm_f32.wgsl".into());
    seen.insert("norm_vec4.wgsl".into());
    assert!(
        sources
            .iter()
            .any(|(n, s)| *n == "softmax.wgsl" && s.contains("fn reduce_sum")),
        "workgroup_sum.wgsl is validated in softmax.wgsl"
    );
    seen.insert("workgroup_sum.wgsl".into());
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    for entry in std::fs::read_dir(dir).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().to_string();
        if name.ends_with(".wgsl") {
            assert!(
                seen.contains(&name),
                "shaders/{name} is not covered by the validation test"
            );
        }
    }
}

/// The cooperative-matrix matmul cannot run on lavapipe (no VK_KHR_cooperative_matrix), so its
/// SPIR-V is checked here: naga specializes and writes it as wgpu's Vulkan backend does. With
/// `--features spirv-val`, SPIRV-Tools' validator (built from source, several minutes) also
/// checks it against Vulkan 1.3's rules; Debian 12's spirv-val predates the extension.
#[test]
fn coop_matmul_compiles_to_valid_spirv() {
    for (sg, f16) in [(32, false), (32, true), (64, false), (16, true)] {
        let src = moto::ops::matmul::coop_source(sg, f16).unwrap();
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{}", e.emit_to_string(&src)));
        let info = naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::all(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("sg {sg}: {e:?}"));
        for (xvec, act) in [(1.0, 1.0), (0.0, 0.0)] {
            // As wgpu does: specialize the overrides first (aligned X and Y with GELU, or not).
            let consts: naga::back::PipelineConstants =
                [("XVEC", xvec), ("YVEC", xvec), ("ACT", act)]
                    .into_iter()
                    .map(|(k, v)| (k.to_string(), v))
                    .collect();
            let (module, info) = naga::back::pipeline_constants::process_overrides(
                &module,
                &info,
                Some((naga::ShaderStage::Compute, "main")),
                &consts,
            )
            .unwrap_or_else(|e| panic!("sg {sg}: {e}"));
            // wgpu's Vulkan options on a Vulkan 1.3 device without robustBufferAccess2.
            let restrict = naga::proc::BoundsCheckPolicy::Restrict;
            let opts = naga::back::spv::Options {
                lang_version: (1, 6),
                bounds_check_policies: naga::proc::BoundsCheckPolicies {
                    index: restrict,
                    buffer: restrict,
                    image_load: restrict,
                    binding_array: naga::proc::BoundsCheckPolicy::Unchecked,
                },
                zero_initialize_workgroup_memory:
                    naga::back::spv::ZeroInitializeWorkgroupMemoryMode::Polyfill,
                force_loop_bounding: true,
                ..Default::default()
            };
            let pipe = naga::back::spv::PipelineOptions {
                shader_stage: naga::ShaderStage::Compute,
                entry_point: "main".into(),
            };
            let words = naga::back::spv::write_vec(&module, &info, &opts, Some(&pipe))
                .unwrap_or_else(|e| panic!("sg {sg}: {e}"));
            let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
            assert!(
                bytes
                    .windows(26)
                    .any(|w| w == b"SPV_KHR_cooperative_matrix"),
                "sg {sg}: the SPIR-V declares the cooperative-matrix extension"
            );
            #[cfg(feature = "spirv-val")]
            {
                use spirv_tools::val::Validator;
                let v = spirv_tools::val::create(Some(spirv_tools::TargetEnv::Vulkan_1_3));
                v.validate(&words, None)
                    .unwrap_or_else(|e| panic!("sg {sg} f16 {f16} XVEC {xvec}: spirv-val: {e}"));
            }
        }
    }
}

/// Each typed uniform block matches its WGSL struct field for field in every source that
/// declares it (ops/uniform.rs).
#[test]
fn typed_parameters_match_their_wgsl_structs() {
    use moto::ops::uniform::{check_wgsl, Uniform};
    use moto::ops::*;
    fn check<U: Uniform>(sources: &[(&str, String)], prefix: &str, name: &str) -> usize {
        let mut n = 0;
        for (file, src) in sources.iter().filter(|(f, _)| f.starts_with(prefix)) {
            check_wgsl::<U>(src, name).unwrap_or_else(|e| panic!("{file}: {e}"));
            n += 1;
        }
        assert!(n > 0, "no source {prefix}");
        n
    }
    let s = all_shader_sources().unwrap();
    let matmuls = check::<matmul::MatmulParams>(&s, "matmul", "Params");
    assert!(matmuls >= 30, "{matmuls} matmul sources");
    check::<matmul::PackXParams>(&s, "pack_x.wgsl", "Params");
    check::<attention::AttentionParams>(&s, "attention", "Params");
    check::<norm::NormParams>(&s, "norm", "Params");
    check::<softmax::SoftmaxParams>(&s, "softmax.wgsl", "Params");
    check::<beam::BeamParams>(&s, "beam.wgsl", "Params");
    check::<embed::EmbedParams>(&s, "embed.wgsl", "Params");
    check::<elementwise::AxpbyParams>(&s, "elementwise.wgsl", "AxpbyParams");
    check::<elementwise::CopyParams>(&s, "copy.wgsl", "Params");
    check::<patch::PatchParams>(&s, "patch.wgsl", "Params");
    check::<vq::VqParams>(&s, "vq.wgsl", "Params");
    check::<moto_mask::MaskParams>(&s, "moto_mask.wgsl", "Params");
    check::<moto::bench::PeakParams>(&s, "peak.wgsl", "Params");
}
