//! A check, when a device opens, that its subgroups hold as many lanes as the driver reports.
//! The subgroup kernels are generated for that size, and a driver that runs fewer lanes
//! leaves outputs unwritten: lavapipe with `LP_NATIVE_VECTOR_WIDTH=1024` reports 32 lanes and
//! runs subgroups of 16. Where the check fails, the device runs the kernels without subgroups.

use wgpu::util::DeviceExt;

const SOURCE: &str = include_str!("../../shaders/subgroup_probe.wgsl");

/// The check's kernel for `wg`-invocation workgroups.
pub fn source(wg: u32) -> crate::Result<String> {
    crate::ops::template::fill("subgroup_probe.wgsl", SOURCE, &[("WG", &wg.to_string())])
}

/// u32 values each invocation writes (see the shader).
const SEEN: usize = 4;

/// `Ok` where one workgroup's subgroups are `size` lanes each, else what the dispatch saw.
pub async fn check(device: &wgpu::Device, queue: &wgpu::Queue, size: u32) -> Result<(), String> {
    let wg = size.max(64);
    let seen = run(device, queue, wg).await?;
    let lanes_sum = size * (size - 1) / 2;
    let want = [size, size, lanes_sum, wg / size];
    match seen.chunks(SEEN).find(|s| *s != want) {
        None => Ok(()),
        Some(s) => Err(format!(
            "the driver reports {size}-lane subgroups, a dispatch saw {} lanes in a subgroup and {} subgroups in {wg} invocations",
            s[1], s[3]
        )),
    }
}

async fn run(device: &wgpu::Device, queue: &wgpu::Queue, wg: u32) -> Result<Vec<u32>, String> {
    let src = source(wg).map_err(|e| e.to_string())?;
    let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
    let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
        label: Some("subgroup_probe"),
        source: wgpu::ShaderSource::Wgsl(src.into()),
    });
    let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
        label: Some("subgroup_probe"),
        layout: None,
        module: &module,
        entry_point: Some("main"),
        compilation_options: Default::default(),
        cache: None,
    });
    let bytes = wg as u64 * SEEN as u64 * 4;
    // All ones: an invocation that writes nothing fails the check.
    let out = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some("subgroup_probe"),
        contents: &vec![0xff; bytes as usize],
        usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
    });
    let back = device.create_buffer(&wgpu::BufferDescriptor {
        label: Some("subgroup_probe readback"),
        size: bytes,
        usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
        mapped_at_creation: false,
    });
    let bind = device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some("subgroup_probe"),
        layout: &pipeline.get_bind_group_layout(0),
        entries: &[wgpu::BindGroupEntry {
            binding: 0,
            resource: out.as_entire_binding(),
        }],
    });
    let mut enc = device.create_command_encoder(&Default::default());
    {
        let mut pass = enc.begin_compute_pass(&Default::default());
        pass.set_pipeline(&pipeline);
        pass.set_bind_group(0, &bind, &[]);
        pass.dispatch_workgroups(1, 1, 1);
    }
    enc.copy_buffer_to_buffer(&out, 0, &back, 0, bytes);
    queue.submit([enc.finish()]);
    if let Some(e) = scope.pop().await {
        return Err(format!("the check did not build: {e}"));
    }
    back.slice(..).map_async(wgpu::MapMode::Read, |_| {});
    device
        .poll(wgpu::PollType::wait_indefinitely())
        .map_err(|e| format!("the check did not finish: {e}"))?;
    let view = back
        .slice(..)
        .get_mapped_range()
        .map_err(|e| format!("the check's readback: {e}"))?;
    Ok(bytemuck::cast_slice(&view).to_vec())
}
