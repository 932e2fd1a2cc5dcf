//! Adapter choice: a user spec (`--adapter` / `MOTO_ADAPTER`) filters, a rank picks.

use crate::error::{Error, Result};

/// Which adapter to use: any mix of a backend (`vulkan`, `metal`, `dx12`, `gl`), a device type
/// (`discrete`, `integrated`, `virtual`, `cpu`) and name substrings, separated by `:` or `,`,
/// all of which must match, and `#N` for the N-th (from 0) of the matching adapters in the
/// order the drivers list them (one process per GPU: `discrete:#1`). Empty = any. Example:
/// `vulkan:llvmpipe`, `discrete`, `nvidia`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AdapterSpec {
    pub backend: Option<wgpu::Backend>,
    pub device_type: Option<wgpu::DeviceType>,
    pub names: Vec<String>,
    pub index: Option<usize>,
}

/// The backends by the names `--adapter` takes, the first of each the one it prints.
const BACKENDS: &[(&[&str], wgpu::Backend)] = &[
    (&["vulkan", "vk"], wgpu::Backend::Vulkan),
    (&["metal"], wgpu::Backend::Metal),
    (&["dx12", "d3d12"], wgpu::Backend::Dx12),
    (&["gl", "gles", "opengl"], wgpu::Backend::Gl),
];

/// The device types by the name `--adapter` takes.
const DEVICE_TYPES: &[(&str, wgpu::DeviceType)] = &[
    ("discrete", wgpu::DeviceType::DiscreteGpu),
    ("integrated", wgpu::DeviceType::IntegratedGpu),
    ("virtual", wgpu::DeviceType::VirtualGpu),
    ("cpu", wgpu::DeviceType::Cpu),
];

impl AdapterSpec {
    pub fn parse(text: &str) -> Result<Self> {
        let mut spec = AdapterSpec::default();
        for tok in text
            .split([':', ','])
            .map(str::trim)
            .filter(|t| !t.is_empty())
        {
            let low = tok.to_ascii_lowercase();
            if let Some(n) = low.strip_prefix('#') {
                spec.index = Some(n.parse().map_err(|_| {
                    Error::input(format!("adapter index `{tok}` is not `#` and a number"))
                })?);
            } else if let Some(&(_, b)) = BACKENDS
                .iter()
                .find(|(names, _)| names.contains(&low.as_str()))
            {
                spec.backend = Some(b);
            } else if let Some(&(_, d)) = DEVICE_TYPES.iter().find(|(name, _)| *name == low) {
                spec.device_type = Some(d);
            } else {
                spec.names.push(low);
            }
        }
        Ok(spec)
    }

    pub fn matches(&self, info: &wgpu::AdapterInfo) -> bool {
        let name = info.name.to_ascii_lowercase();
        let driver = info.driver.to_ascii_lowercase();
        self.backend.is_none_or(|b| b == info.backend)
            && self.device_type.is_none_or(|d| d == info.device_type)
            && self
                .names
                .iter()
                .all(|n| name.contains(n) || driver.contains(n))
    }
}

/// The spec as `--adapter` takes it (backend, type and names joined by ':'; "any" when empty).
impl std::fmt::Display for AdapterSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Only the tables' values parse; a spec built by hand may hold another.
        let backend = self.backend.map(|b| {
            BACKENDS
                .iter()
                .find(|e| e.1 == b)
                .map_or("other backend", |e| e.0[0])
        });
        let dtype = self.device_type.map(|d| {
            DEVICE_TYPES
                .iter()
                .find(|e| e.1 == d)
                .map_or("other type", |e| e.0)
        });
        let index = self.index.map(|i| format!("#{i}"));
        let parts: Vec<&str> = backend
            .into_iter()
            .chain(dtype)
            .chain(self.names.iter().map(String::as_str))
            .chain(index.as_deref())
            .collect();
        if parts.is_empty() {
            f.write_str("any")
        } else {
            f.write_str(&parts.join(":"))
        }
    }
}

/// Hardware first: discrete, then integrated, virtual, CPU (lavapipe), other.
fn rank(t: wgpu::DeviceType) -> u32 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    }
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::all();
    wgpu::Instance::new(desc)
}

/// Every adapter the compiled backends can see.
pub async fn list_adapters() -> Vec<wgpu::Adapter> {
    instance().enumerate_adapters(wgpu::Backends::all()).await
}

pub(crate) async fn pick(spec: &AdapterSpec) -> Result<wgpu::Adapter> {
    let all = list_adapters().await;
    let seen: Vec<String> = all
        .iter()
        .map(|a| describe_adapter(&a.get_info()))
        .collect();
    let mut matching: Vec<wgpu::Adapter> = all
        .into_iter()
        .filter(|a| spec.matches(&a.get_info()))
        .collect();
    // By index: the drivers' own order, so that `#N` names the same GPU in every process.
    if spec.index.is_none() {
        matching.sort_by_key(|a| rank(a.get_info().device_type));
    }
    let count = matching.len();
    matching
        .into_iter()
        .nth(spec.index.unwrap_or(0))
        .ok_or_else(|| Error::NoAdapter {
            detail: if seen.is_empty() {
                String::new()
            } else if count > 0 {
                format!(
                    " matching `{spec}`: {count} adapter(s) match (present: {})",
                    seen.join("; ")
                )
            } else {
                format!(" matching `{spec}` (present: {})", seen.join("; "))
            },
        })
}

pub fn describe_adapter(info: &wgpu::AdapterInfo) -> String {
    format!(
        "{} [{:?}, {:?}, driver {} {}]",
        info.name, info.backend, info.device_type, info.driver, info.driver_info
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spec_parses_backend_type_and_names() {
        let s = AdapterSpec::parse("vulkan:llvmpipe").unwrap();
        assert_eq!(s.backend, Some(wgpu::Backend::Vulkan));
        assert_eq!(s.names, vec!["llvmpipe".to_string()]);
        let s = AdapterSpec::parse("CPU, Foo").unwrap();
        assert_eq!(s.device_type, Some(wgpu::DeviceType::Cpu));
        assert_eq!(s.names, vec!["foo".to_string()]);
        assert_eq!(AdapterSpec::parse("").unwrap(), AdapterSpec::default());
        assert_eq!(AdapterSpec::parse("discrete:#2").unwrap().index, Some(2));
        assert!(AdapterSpec::parse("#x").is_err());
    }

    #[test]
    fn spec_prints_as_it_is_given() {
        for text in ["vulkan:discrete:rtx", "cpu:foo", "metal", "discrete:#1"] {
            let spec = AdapterSpec::parse(text).unwrap();
            assert_eq!(spec.to_string(), text);
            assert_eq!(AdapterSpec::parse(&spec.to_string()).unwrap(), spec);
        }
        assert_eq!(AdapterSpec::default().to_string(), "any");
        assert_eq!(
            AdapterSpec::parse("Discrete, VK").unwrap().to_string(),
            "vulkan:discrete"
        );
    }
}
