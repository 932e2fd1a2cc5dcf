//! What kernel plans choose by: the device's facts, not switches. A [`DeviceProfile`] is read
//! off an open [`Gpu`] ([`Gpu::device_profile`]), or made for a device that is not here (a GPU's
//! 32-lane subgroups, lavapipe's 8) so that plans are tested, and their kernels dumped and
//! validated, without that device.

use super::Gpu;

/// Which of the two kernel families a device runs (docs/KERNELS.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Family {
    /// Many invocations per matmul, weights in buffers, workgroup-memory tiles.
    Gpu,
    /// lavapipe: a workgroup per thread, subgroups as SIMD lanes, long row tiles per lane,
    /// weights in textures.
    Cpu,
}

/// The facts of a device that kernel plans use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct DeviceProfile {
    pub family: Family,
    /// The fixed subgroup size, where SUBGROUP is on and min == max (and the device's check
    /// at opening agreed).
    pub subgroup: Option<u32>,
    pub f16: bool,
    /// Read-only Rgba32Uint storage textures.
    pub storage_texture: bool,
    /// 16×16×16 f16 → f32 cooperative matrices, opened for use.
    pub coop: bool,
    /// Largest 2-D texture side.
    pub max_texture_side: u32,
    /// Invocations and bytes of workgroup memory a workgroup may use; its largest x size.
    pub max_invocations: u32,
    pub max_workgroup_x: u32,
    pub max_workgroup_storage: u32,
}

impl DeviceProfile {
    /// A discrete GPU as the plans see one: `subgroup` lanes (32 on NVIDIA, 64 or 32 on AMD),
    /// f16, no storage-texture weights, WebGPU's default workgroup limits, 16384-texel textures.
    pub fn discrete_gpu(subgroup: u32) -> DeviceProfile {
        DeviceProfile {
            family: Family::Gpu,
            subgroup: Some(subgroup),
            f16: true,
            storage_texture: false,
            coop: false,
            max_texture_side: 16384,
            max_invocations: 256,
            max_workgroup_x: 256,
            max_workgroup_storage: 16 * 1024,
        }
    }

    /// lavapipe at `subgroup` lanes (8 at 256-bit vectors, 16 at 512).
    pub fn lavapipe(subgroup: u32) -> DeviceProfile {
        DeviceProfile {
            family: Family::Cpu,
            subgroup: Some(subgroup),
            f16: true,
            storage_texture: true,
            coop: false,
            max_texture_side: 16384,
            max_invocations: 1024,
            max_workgroup_x: 1024,
            max_workgroup_storage: 32 * 1024,
        }
    }

    /// Whether a `width` × `height` texture fits.
    pub fn texture_fits(&self, width: usize, height: usize) -> bool {
        let max = self.max_texture_side as usize;
        (1..=max).contains(&width) && (1..=max).contains(&height)
    }
}

impl Gpu {
    /// This device's profile, with the kernel family `KernelOverrides::kernels_for` asks for.
    pub fn device_profile(&self) -> DeviceProfile {
        let l = &self.limits;
        DeviceProfile {
            family: match self.kernel_device() {
                wgpu::DeviceType::Cpu => Family::Cpu,
                _ => Family::Gpu,
            },
            subgroup: self.caps.subgroup,
            f16: self.caps.f16,
            storage_texture: self.caps.storage_texture,
            coop: self.caps.coop,
            max_texture_side: l.max_texture_dimension_2d,
            max_invocations: l.max_compute_invocations_per_workgroup,
            max_workgroup_x: l.max_compute_workgroup_size_x,
            max_workgroup_storage: l.max_compute_workgroup_storage_size,
        }
    }
}
