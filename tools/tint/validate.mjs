// node validate.mjs DIR: every kernel of DIR/manifest.json (`moto kernels --dump DIR`) compiled by
// Tint and made into a compute pipeline per entry point, with its override constants at their
// defaults and at a second set (every flag on, every u32 at 1), on a device with shader-f16 and
// subgroups and the adapter's largest limits, as the engine requests them. Exits 1 on any error.
import { create, globals } from 'webgpu';
import { readFileSync } from 'node:fs';
import { join } from 'node:path';

Object.assign(globalThis, globals);
const dir = process.argv[2];
if (!dir) {
  console.error('usage: node validate.mjs DIR');
  process.exit(2);
}
const manifest = JSON.parse(readFileSync(join(dir, 'manifest.json'), 'utf8'));
const gpu = create(['backend=null']);
const adapter = await gpu.requestAdapter();
const features = ['shader-f16', 'subgroups'];
for (const f of features) {
  if (!adapter.features.has(f)) {
    console.error(`the null adapter lacks ${f}`);
    process.exit(1);
  }
}
const requiredLimits = {};
for (const k in adapter.limits) requiredLimits[k] = adapter.limits[k];
const device = await adapter.requestDevice({ requiredFeatures: features, requiredLimits });

let failed = 0, checked = 0, exempt = 0;
for (const k of manifest) {
  if (k.exempt) {
    exempt++;
    console.log(`exempt  ${k.name}: ${k.exempt}`);
    continue;
  }
  const code = readFileSync(join(dir, k.webgpu_file), 'utf8');
  const errors = [];
  device.pushErrorScope('validation');
  const module = device.createShaderModule({ code, label: k.name });
  const info = await module.getCompilationInfo();
  for (const m of info.messages) {
    if (m.type === 'error') errors.push(`${m.lineNum}:${m.linePos} ${m.message}`);
  }
  const moduleError = await device.popErrorScope();
  if (moduleError && errors.length === 0) errors.push(moduleError.message);
  if (errors.length === 0) {
    const second = Object.fromEntries(k.overrides.map((o) => [o, 1]));
    for (const entryPoint of k.entries) {
      for (const constants of [{}, second]) {
        device.pushErrorScope('validation');
        device.createComputePipeline({ layout: 'auto', compute: { module, entryPoint, constants } });
        const e = await device.popErrorScope();
        if (e) errors.push(`pipeline ${entryPoint} ${JSON.stringify(constants)}: ${e.message}`);
      }
    }
  }
  checked++;
  if (errors.length) {
    failed++;
    console.log(`FAILED  ${k.name} (${k.webgpu_file})`);
    for (const e of errors) console.log(`    ${e.split('\n').join('\n    ')}`);
  }
}
console.log(`${checked - failed} of ${checked} kernels valid WebGPU for Tint; ${exempt} exempt`);
process.exit(failed ? 1 : 0);
