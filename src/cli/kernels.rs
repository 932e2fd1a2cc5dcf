//! `moto kernels --dump DIR [--for gpu|cpu]`: every WGSL source the engine can generate, one
//! file each, with a manifest a WebGPU implementation (Tint, through `tools/tint`) validates
//! them from: the matmul kernels the plans return for the models' problems on a GPU (32- and
//! 64-lane subgroups) and on lavapipe (8 and 16 lanes), and every other kernel's sources.

use moto::error::{Error, Result};
use std::path::Path;

/// One dumped kernel, as `manifest.json` lists it.
#[derive(serde::Serialize)]
struct Entry {
    /// What the kernel is (the name `ops::all_shader_sources` gives it).
    name: String,
    /// The file beside the manifest: the source as the engine builds it (naga's target).
    file: String,
    /// The same source as a WebGPU compiler takes it: `enable` directives first.
    webgpu_file: String,
    /// Compute entry points.
    entries: Vec<String>,
    /// Override constants the pipelines set.
    overrides: Vec<String>,
    /// Why a WebGPU compiler cannot take it, where it cannot (wgpu-only extensions).
    exempt: Option<&'static str>,
}

/// A file name from a kernel's description.
fn slug(i: usize, name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect();
    let s = s
        .split('-')
        .filter(|p| !p.is_empty())
        .collect::<Vec<_>>()
        .join("-");
    let s: String = s.trim_end_matches("-wgsl").chars().take(80).collect();
    format!("{i:03}-{}", s.trim_end_matches('-'))
}

/// `src` with the `enable` directives a WebGPU compiler needs: naga 30 takes f16 and subgroup
/// operations without them (and rejects `enable subgroups;`), Tint requires them.
fn webgpu_source(src: &str, module: &naga::Module) -> String {
    let uses_f16 = module.types.iter().any(|(_, t)| {
        matches!(
            t.inner,
            naga::TypeInner::Scalar(naga::Scalar {
                kind: naga::ScalarKind::Float,
                width: 2
            }) | naga::TypeInner::Vector {
                scalar: naga::Scalar {
                    kind: naga::ScalarKind::Float,
                    width: 2
                },
                ..
            }
        )
    });
    let uses_subgroups = src.contains("subgroup");
    let mut head = String::new();
    if uses_f16 && !src.contains("enable f16;") {
        head.push_str("enable f16;\n");
    }
    if uses_subgroups {
        head.push_str("enable subgroups;\n");
    }
    // Directives must open the module: move the source's own first.
    let (directives, body): (Vec<&str>, Vec<&str>) = src
        .lines()
        .partition(|l| l.trim_start().starts_with("enable "));
    format!(
        "{}{head}{}\n",
        directives
            .iter()
            .map(|l| format!("{l}\n"))
            .collect::<String>(),
        body.join("\n")
    )
}

/// The kernels to dump for `target` (`gpu`, `cpu`, or both): every listed source, then each
/// matmul spec the plans return on those devices, without repeats.
fn kernels(target: Option<&str>) -> Result<Vec<(String, String)>> {
    use moto::gpu::{DeviceProfile, KernelOverrides};
    let devices: Vec<(&str, DeviceProfile)> = [
        ("gpu, 32 lanes", DeviceProfile::discrete_gpu(32)),
        ("gpu, 64 lanes", DeviceProfile::discrete_gpu(64)),
        ("cpu, 8 lanes", DeviceProfile::lavapipe(8)),
        ("cpu, 16 lanes", DeviceProfile::lavapipe(16)),
    ]
    .into_iter()
    .filter(|(label, _)| target.is_none_or(|t| label.starts_with(t)))
    .collect();
    let mut out: Vec<(String, String)> = moto::ops::all_shader_sources()?
        .into_iter()
        .map(|(n, s)| (n.to_string(), s))
        .collect();
    for (label, dev) in devices {
        for spec in moto::ops::matmul::model_specs(&dev, &KernelOverrides::default()) {
            let src = spec.source()?;
            if !out.iter().any(|(_, s)| *s == src) {
                out.push((format!("{} ({label}) {spec:?}", spec.name()), src));
            }
        }
    }
    Ok(out)
}

pub fn dump(dir: &Path, target: Option<&str>) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::Io {
        path: dir.to_path_buf(),
        source: e,
    })?;
    let mut manifest = Vec::new();
    for (i, (name, src)) in kernels(target)?.iter().enumerate() {
        let module = naga::front::wgsl::parse_str(src)
            .map_err(|e| Error::Gpu(format!("{name}: {}", e.emit_to_string(src))))?;
        let base = slug(i, name);
        let (file, webgpu_file) = (format!("{base}.wgsl"), format!("{base}.webgpu.wgsl"));
        let write = |f: &str, text: &str| {
            let p = dir.join(f);
            std::fs::write(&p, text).map_err(|e| Error::Io {
                path: p.clone(),
                source: e,
            })
        };
        write(&file, src)?;
        write(&webgpu_file, &webgpu_source(src, &module))?;
        manifest.push(Entry {
            name: name.to_string(),
            file,
            webgpu_file,
            entries: module
                .entry_points
                .iter()
                .filter(|e| e.stage == naga::ShaderStage::Compute)
                .map(|e| e.name.clone())
                .collect(),
            overrides: module
                .overrides
                .iter()
                .filter_map(|(_, o)| o.name.clone())
                .collect(),
            exempt: src
                .lines()
                .any(|l| l.trim() == "enable wgpu_cooperative_matrix;")
                .then_some("cooperative matrices are a wgpu extension (wgpu_cooperative_matrix)"),
        });
    }
    let p = dir.join("manifest.json");
    let json = serde_json::to_vec_pretty(&manifest).map_err(|e| Error::Gpu(e.to_string()))?;
    std::fs::write(&p, json).map_err(|e| Error::Io {
        path: p.clone(),
        source: e,
    })?;
    println!("{} kernels written to {}", manifest.len(), dir.display());
    Ok(())
}
