//! Adapter choice: a user spec (`--adapter` / `MOTO_ADAPTER`) filters, a rank picks.

use crate::error::{Error, Result};

/// Which adapter to use: any mix of a backend (`vulkan`, `metal`, `dx12`, `gl`), a device type
/// (`discrete`, `integrated`, `virtual`, `cpu`) and name substrings, separated by `:` or `,`,
/// all of which must match. Empty = any. Example: `vulkan:llvmpipe`, `discrete`, `nvidia`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AdapterSpec {
    pub backend: Option<wgpu::Backend>,
    pub device_type: Option<wgpu::DeviceType>,
    pub names: Vec<String>,
}

impl AdapterSpec {
    pub fn parse(text: &str) -> Result<Self> {
        let mut spec = AdapterSpec::default();
        for tok in text.split([':', ',']).map(str::trim).filter(|t| !t.is_empty()) {
            let low = tok.to_ascii_lowercase();
            let backend = match low.as_str() {
                "vulkan" | "vk" => Some(wgpu::Backend::Vulkan),
                "metal" => Some(wgpu::Backend::Metal),
                "dx12" | "d3d12" => Some(wgpu::Backend::Dx12),
                "gl" | "gles" | "opengl" => Some(wgpu::Backend::Gl),
                _ => None,
            };
            let dtype = match low.as_str() {
                "discrete" => Some(wgpu::DeviceType::DiscreteGpu),
                "integrated" => Some(wgpu::DeviceType::IntegratedGpu),
                "virtual" => Some(wgpu::DeviceType::VirtualGpu),
                "cpu" => Some(wgpu::DeviceType::Cpu),
                _ => None,
            };
            if let Some(b) = backend {
                spec.backend = Some(b);
            } else if let Some(d) = dtype {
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
            && self.names.iter().all(|n| name.contains(n) || driver.contains(n))
    }
}

/// The spec as `--adapter` takes it (backend, type and names joined by ':'; "any" when empty).
impl std::fmt::Display for AdapterSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let backend = self.backend.map(|b| match b {
            wgpu::Backend::Vulkan => "vulkan",
            wgpu::Backend::Metal => "metal",
            wgpu::Backend::Dx12 => "dx12",
            wgpu::Backend::Gl => "gl",
            _ => "other backend",
        });
        let dtype = self.device_type.map(|d| match d {
            wgpu::DeviceType::DiscreteGpu => "discrete",
            wgpu::DeviceType::IntegratedGpu => "integrated",
            wgpu::DeviceType::VirtualGpu => "virtual",
            wgpu::DeviceType::Cpu => "cpu",
            wgpu::DeviceType::Other => "other type",
        });
        let parts: Vec<&str> = backend.into_iter().chain(dtype).chain(self.names.iter().map(String::as_str)).collect();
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
    let seen: Vec<String> = all.iter().map(|a| describe_adapter(&a.get_info())).collect();
    let mut matching: Vec<wgpu::Adapter> = all.into_iter().filter(|a| spec.matches(&a.get_info())).collect();
    matching.sort_by_key(|a| rank(a.get_info().device_type));
    matching.into_iter().next().ok_or_else(|| Error::NoAdapter {
        detail: if seen.is_empty() {
            String::new()
        } else {
            format!(" matching `{spec}` (present: {})", seen.join("; "))
        },
    })
}

pub fn describe_adapter(info: &wgpu::AdapterInfo) -> String {
    format!("{} [{:?}, {:?}, driver {} {}]", info.name, info.backend, info.device_type, info.driver, info.driver_info)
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
    }

    #[test]
    fn spec_prints_as_it_is_given() {
        for text in ["vulkan:discrete:rtx", "cpu:foo", "metal"] {
            let spec = AdapterSpec::parse(text).unwrap();
            assert_eq!(spec.to_string(), text);
            assert_eq!(AdapterSpec::parse(&spec.to_string()).unwrap(), spec);
        }
        assert_eq!(AdapterSpec::default().to_string(), "any");
        assert_eq!(AdapterSpec::parse("Discrete, VK").unwrap().to_string(), "vulkan:discrete");
    }
}
