//! Matmul with fused epilogue: Y = act(X·W + b) + R. Weights are packed once at load into
//! (Kp, Np) row-major f32 (K, N rounded up to 4, zero padded), from either the PyTorch Linear
//! layout (N, K) or the HF Conv1D layout (K, N), so one kernel serves both.

mod plan;
mod scratch;
mod source;
mod tiles;
mod weight;

pub use plan::{model_specs, plan, scratch_reads, Kernel, MatmulSpec, Plan, Problem};
pub(crate) use scratch::{fill_scratch, queue_copies};
use scratch::{pack_residual, pack_x};
pub use scratch::{PackXParams, PACK_X};
pub use source::*;
pub use tiles::*;
pub use weight::*;

use super::u32_of;
use super::uniform::Uniform;
use crate::error::{Error, Result};
use crate::gpu::{Binding, DType, Graph, KernelDesc, Tensor};

crate::uniform! {
    /// matmul_common.wgsl's `Params`: sizes (N/4 as np4), batch strides (elements; sb in
    /// vec4), element offsets, row strides, the bias offset (vec4), the run-time epilogue
    /// flags and the texture weight's blocks per row (as a shift).
    pub struct MatmulParams {
        pub m: u32, pub k: u32, pub n: u32, pub np4: u32,
        pub sx: u32, pub sb: u32, pub sy: u32, pub sr: u32,
        pub x_off: u32, pub b_off: u32, pub y_off: u32, pub r_off: u32,
        pub ldx: u32, pub ldy: u32, pub ldr: u32, pub bias_off: u32,
        pub relu: u32, pub has_bias: u32, pub has_res: u32, pub tex_shift: u32,
    }
}

/// Epilogue activation, applied after the bias and before the residual add.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Act {
    None = 0,
    /// Exact GELU, 0.5·x·(1 + erf(x/√2)) (HF "gelu").
    Gelu = 1,
    /// GELU, tanh approximation (HF "gelu_new").
    GeluTanh = 2,
    Relu = 3,
    Tanh = 4,
}

#[derive(Clone, Copy, Debug, Default)]
pub struct Epilogue<'a> {
    pub act: Option<Act>,
    /// Added after the activation; same shape as Y.
    pub residual: Option<&'a Tensor>,
}

/// Which kernel variant to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// Subgroup kernel when the adapter has a fixed subgroup size and M is not tiny.
    Auto,
    /// Portable kernel with TM rows per invocation (1 to 8).
    Portable(u32),
    /// Subgroup kernel, column groups per lane chosen by shape.
    Subgroup,
    /// Subgroup kernel with two column groups per lane (matmul_sg2), whatever the shape.
    Subgroup2,
    /// Subgroup kernel with four column groups per lane (matmul_sg4), whatever the shape: f32
    /// texture weights only (CPU adapters).
    Subgroup4,
    /// Workgroup-memory tiles of 16·TR rows × 64 columns (matmul_tiled), TR = 1, 2 or 4 rows
    /// per invocation: what GPUs run (buffer weights only).
    Tiled(u32),
    /// TM = 1 to 16 rows per workgroup, K split over 32 slices of invocations
    /// (matmul_splitk): what GPUs run at 1–16 rows (buffer weights only).
    SplitK(u32),
    /// 64 × 64 tiles on 16×16×16 f16 cooperative matrices with f32 accumulation
    /// (matmul_coop): adapters with `Caps::coop` (mm_coop) at more than 16 rows.
    Coop,
    /// matmul_coop with its cooperative-matrix operations emulated ([`coop_emulated_source`]):
    /// checks the rest of that kernel on adapters without them (needs f16 and a fixed subgroup
    /// size); slow, for tests.
    CoopEmulated,
}

/// Whether the f16 kernel with 8 columns per lane can read this weight: Np % 8 == 0 and the
/// weight and its batch stride start on 16-byte boundaries (both counted in vec4 columns).
fn h8_fits(w: &PackedWeight, np4: usize, sb4: usize) -> bool {
    w.f16 && np4.is_multiple_of(2) && (w.offset() / 4).is_multiple_of(2) && sb4.is_multiple_of(2)
}

/// Full description of one matmul dispatch over `batch` independent problems.
#[derive(Clone, Copy)]
pub struct MatmulArgs<'a> {
    pub x: &'a Tensor,
    pub w: &'a PackedWeight,
    pub y: &'a Tensor,
    pub m: usize,
    pub batch: usize,
    /// Row stride of X and Y (elements); batch strides of X, B (in f32), Y.
    pub ldx: usize,
    pub ldy: usize,
    pub sx: usize,
    pub sb: usize,
    pub sy: usize,
    /// Row and batch stride of the residual (batch stride 0 = one residual for every batch).
    pub ldr: usize,
    pub sr: usize,
    pub epi: Epilogue<'a>,
    pub variant: Variant,
}

/// Records Y = act(X·W + b) + R for `args`: its [`plan`] on this device, executed.
pub fn record(g: &mut Graph, a: &MatmulArgs) -> Result<()> {
    let (k, n) = (a.w.k, a.w.n);
    let np4 = pad4(n) / 4;
    if !a.sb.is_multiple_of(4) || !a.w.offset().is_multiple_of(4) {
        return Err(Error::shape("packed weight offsets must be multiples of 4"));
    }
    let problem = Problem {
        m: a.m,
        k,
        n,
        batch: a.batch,
        f16: a.w.f16,
        texture: a.w.buffer().is_none(),
        h8_fits: h8_fits(a.w, np4, a.sb / 4),
        residual: a.epi.residual.is_some(),
        weight_stride: a.sb,
        variant: a.variant,
    };
    let spec = match plan(&problem, &g.gpu.device_profile(), &g.gpu.overrides)? {
        Plan::SplitRows { head } => return record_tail_apart(g, a, a.m - head),
        Plan::Run(spec) => spec,
    };
    let (ldr, r_off, sr) = match a.epi.residual {
        Some(r) => (a.ldr, r.offset, a.sr),
        None => (0, 0, 0),
    };
    let words = MatmulParams {
        m: u32_of(a.m, "M")?,
        k: u32_of(k, "K")?,
        n: u32_of(n, "N")?,
        np4: u32_of(np4, "N/4")?,
        sx: u32_of(a.sx, "batch stride")?,
        sb: u32_of(a.sb / 4, "batch stride")?,
        sy: u32_of(a.sy, "batch stride")?,
        sr: u32_of(sr, "batch stride")?,
        x_off: u32_of(a.x.offset, "offset")?,
        b_off: u32_of(a.w.offset() / 4, "offset")?,
        y_off: u32_of(a.y.offset, "offset")?,
        r_off: u32_of(r_off, "offset")?,
        ldx: u32_of(a.ldx, "row stride")?,
        ldy: u32_of(a.ldy, "row stride")?,
        ldr: u32_of(ldr, "row stride")?,
        bias_off: a.w.bias.as_ref().map_or(0, |b| (b.offset / 4) as u32),
        relu: (a.epi.act == Some(Act::Relu)) as u32, // other activations are the ACT specialization
        has_bias: a.w.bias.is_some() as u32,
        has_res: a.epi.residual.is_some() as u32,
        tex_shift: match &a.w.store {
            WeightStore::Texture(_, l) => l.shift,
            WeightStore::Buffer(_) => 0,
        },
    };
    let xvec = k % 4 == 0
        && a.ldx.is_multiple_of(4)
        && a.x.offset.is_multiple_of(4)
        && (a.batch <= 1 || a.sx.is_multiple_of(4));
    // X loads sit in the inner loop and the activation would run masked for every output
    // whichever is chosen: both are specializations (ReLU, cheap, is not).
    let act = match a.epi.act {
        None | Some(Act::Relu) => 0, // ReLU is the run-time flag above
        Some(act) => act as u32,
    };
    let aligned = |off: usize, ld: usize, stride: usize| {
        off.is_multiple_of(4) && ld.is_multiple_of(4) && (a.batch <= 1 || stride.is_multiple_of(4))
    };
    let yvec = n % 4 == 0
        && aligned(a.y.offset, a.ldy, a.sy)
        && (a.epi.residual.is_none() || aligned(r_off, ldr, sr));
    let consts: [(&'static str, f64); 3] = [
        ("XVEC", xvec as u32 as f64),
        ("ACT", act as f64),
        ("YVEC", yvec as u32 as f64),
    ];
    let bias = a.w.bias.as_ref().map_or(Binding::None, Binding::T);
    let res = a.epi.residual.map_or(Binding::None, Binding::T);
    let b = a.w.buffer().map_or(Binding::None, Binding::T);
    // X, the residual (or, without one, X again: bound, never read) in scratch textures where
    // the spec reads them from there.
    let reads = spec.reads();
    let xt = reads.x.then(|| pack_x(g, a)).transpose()?;
    let rt = match (reads.residual, a.epi.residual) {
        (true, Some(r)) => Some(pack_residual(g, a, r)?),
        (true, None) => xt.clone(),
        (false, _) => None,
    };
    let mut binds = vec![
        Binding::T(a.x),
        Binding::T(a.x),
        b,
        bias,
        res,
        Binding::T(a.y),
        res,
        Binding::T(a.y),
    ];
    if let WeightStore::Texture(tex, _) = &a.w.store {
        binds.push(Binding::Tex(&tex.view));
    }
    binds.extend(xt.iter().chain(&rt).map(|t| Binding::Tex(&t.view)));
    let kd = KernelDesc {
        name: spec.name(),
        source: spec.cached_source()?,
        entry: "main",
        bindings: spec.bindings(),
    };
    g.dispatch(
        &kd,
        &consts,
        &binds,
        &words.bytes(),
        spec.grid(a.m, np4, a.batch),
    )
}

/// Records `a` as two matmuls: its first M − `tail` rows, then its last `tail` rows (X, Y and
/// the residual viewed from that row on; a residual of row stride 0 is one row for all).
fn record_tail_apart(g: &mut Graph, a: &MatmulArgs, tail: usize) -> Result<()> {
    let head = a.m - tail;
    record(g, &MatmulArgs { m: head, ..*a })?;
    let x = a.x.offset_view(head * a.ldx, &[tail, a.ldx]);
    let y = a.y.offset_view(head * a.ldy, &[tail, a.ldy]);
    let r = a
        .epi
        .residual
        .map(|r| r.offset_view(head * a.ldr, &[tail, a.ldr]));
    let epi = Epilogue {
        residual: r.as_ref(),
        ..a.epi
    };
    record(
        g,
        &MatmulArgs {
            x: &x,
            y: &y,
            m: tail,
            epi,
            variant: Variant::Auto,
            ..*a
        },
    )
}

/// Y (.., N) = act(X (.., K)·W + b) + R, X contiguous; returns a new pooled tensor.
pub fn matmul(g: &mut Graph, x: &Tensor, w: &PackedWeight, epi: Epilogue) -> Result<Tensor> {
    matmul_variant(g, x, w, epi, Variant::Auto)
}

pub fn matmul_variant(
    g: &mut Graph,
    x: &Tensor,
    w: &PackedWeight,
    epi: Epilogue,
    variant: Variant,
) -> Result<Tensor> {
    if x.dtype != DType::F32 || x.cols() != w.k {
        return Err(Error::shape(format!(
            "matmul: X {:?} does not match weight K = {}",
            x.shape, w.k
        )));
    }
    let m = x.rows();
    let mut shape = x.shape.clone();
    *shape.last_mut().unwrap_or(&mut 0) = w.n;
    if shape.is_empty() {
        shape = vec![w.n];
    }
    if let Some(r) = epi.residual {
        if r.shape != shape {
            return Err(Error::shape(format!(
                "matmul: residual {:?} does not match output {shape:?}",
                r.shape
            )));
        }
    }
    let y = g.gpu.alloc(&shape, DType::F32)?;
    record(
        g,
        &MatmulArgs {
            x,
            w,
            y: &y,
            m,
            batch: 1,
            ldx: w.k,
            ldy: w.n,
            sx: 0,
            sb: 0,
            sy: 0,
            ldr: w.n,
            sr: 0,
            epi,
            variant,
        },
    )?;
    Ok(y)
}
