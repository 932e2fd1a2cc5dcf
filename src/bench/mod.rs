//! Benchmarks (`moto bench`, `cargo bench`): the kernel table (kernels.rs) and the model
//! stages at the released sizes (stages.rs), as rows of ms, GFLOP/s or GB/s, the share of the
//! adapter's arithmetic peak measured by an FMA probe, dispatches and memory.

mod kernels;
mod stages;
mod variants;

pub use kernels::*;
pub use stages::*;

use crate::error::{Error, Result};
use crate::gpu::{BindKind, Binding, DType, Gpu, Graph, KernelDesc, Tensor};
use crate::ops::attention::{self, Attention};
use crate::ops::matmul::{self, Epilogue, PackedWeight, Variant, WeightLayout};
use crate::ops::norm;
use std::sync::Arc;
use std::time::Instant;

/// One benchmark result row.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct Row {
    /// The stage or kernel (`moto bench --json` names it `stage`, with ms, gflops, dispatches
    /// and adapter, so that runs compare by script).
    #[serde(rename = "stage")]
    pub kernel: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub m: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub k: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub n: Option<usize>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shape: Option<String>,
    pub ms: f64,
    /// Fastest and slowest of the timed runs whose median is `ms` (stage rows): how far this
    /// host's speed moved during the row.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ms_range: Option<[f64; 2]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gflops: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gbps: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub peak_share: Option<f64>,
    /// Dispatches recorded for one run of a stage.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dispatches: Option<usize>,
    /// Graph submissions of one run of a stage.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub submissions: Option<u64>,
    /// Host ms of one run spent recording, encoding and submitting its graphs (median), while
    /// the GPU waits for them: what a fast GPU cannot hide.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub host_ms: Option<f64>,
    /// Share of the stage's GPU time spent in matmul kernels (timestamp queries).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub matmul_share: Option<f64>,
    /// The stage's main matmul shape (its FFN up-projection, the most FLOPs of any matmul) and
    /// the stage's GFLOP/s as a share of the engine's matmul GFLOP/s there, in the same run.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub main_matmul: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vs_matmul: Option<f64>,
    /// How many times faster than its baseline measured in the same run (the KV-cache decode
    /// against the official full recompute).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub speedup: Option<f64>,
    /// The default kernel's time over this one's, median of interleaved rounds (variant rows,
    /// see variants.rs): above 1, this kernel ran faster than the default.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vs_default: Option<f64>,
    /// GPU memory held (weights and inputs + activation pool) and peak host RSS since the
    /// table began, MiB.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gpu_mib: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rss_mib: Option<f64>,
    /// Storage of the stage's weights ("f32" or "f16"), for model stages.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
    pub adapter: String,
    /// Per-kernel GPU-time table of the profiled run (`moto bench --profile` prints it under the row).
    #[serde(skip)]
    pub profile: Option<String>,
}

impl Row {
    /// A row for `kernel` on `gpu`'s adapter, every measurement empty.
    pub fn on(gpu: &Gpu, kernel: &str) -> Row {
        Row {
            kernel: kernel.into(),
            adapter: gpu.adapter_name(),
            ..Default::default()
        }
    }

    /// Adds what a [`census`] of the stage found.
    fn with(self, c: Census) -> Row {
        Row {
            dispatches: Some(c.dispatches),
            submissions: Some(c.submissions),
            host_ms: Some(c.host_ms),
            matmul_share: c.matmul_share,
            profile: c.profile,
            ..self
        }
    }
}

/// Starts the peak RSS count again from the current RSS (Linux: `5` into clear_refs), so that
/// each table of a full `moto bench` reports its own peak, not an earlier table's.
fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// Peak resident set size of this process in MiB (Linux), if known.
pub fn peak_rss_mib() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn gpu_mib(gpu: &Gpu) -> f64 {
    (gpu.held_bytes() + gpu.pool_bytes()) as f64 / (1 << 20) as f64
}

/// Per-kernel totals of a profiled submission, largest first.
pub fn profile_table(times: &[crate::gpu::KernelTime]) -> String {
    let mut by: std::collections::BTreeMap<&str, (usize, f64)> = Default::default();
    for t in times {
        let e = by.entry(t.label).or_default();
        e.0 += 1;
        e.1 += t.ms;
    }
    let total: f64 = times.iter().map(|t| t.ms).sum();
    let mut v: Vec<_> = by.into_iter().collect();
    v.sort_by(|a, b| b.1 .1.total_cmp(&a.1 .1));
    let mut s = format!(
        "  {:<16} {:>6} {:>10} {:>6}\n",
        "kernel", "calls", "ms", "share"
    );
    for (k, (n, ms)) in v {
        s.push_str(&format!(
            "  {k:<16} {n:>6} {ms:>10.2} {:>5.1}%\n",
            100.0 * ms / total.max(1e-12)
        ));
    }
    s
}

/// Share of GPU time in matmul kernels among profiled kernel `times`, and their per-kernel table.
fn share_of(times: &[crate::gpu::KernelTime]) -> (Option<f64>, Option<String>) {
    let table = (!times.is_empty()).then(|| profile_table(times));
    let total: f64 = times.iter().map(|t| t.ms).sum();
    let mm: f64 = times
        .iter()
        .filter(|t| t.label.starts_with("matmul"))
        .map(|t| t.ms)
        .sum();
    ((total > 0.0).then(|| mm / total), table)
}

/// [`share_of`] for one profiled run of `body`.
fn matmul_share(
    gpu: &Arc<Gpu>,
    body: &mut impl FnMut(&mut Graph) -> Result<()>,
) -> Result<(Option<f64>, Option<String>)> {
    if !gpu.caps.timestamp {
        return Ok((None, None));
    }
    let mut g = gpu.graph();
    body(&mut g)?;
    let (_, times) = g.submit_profiled()?;
    Ok(share_of(&times))
}

/// What one call of `f` (a forward that submits its own graphs) costs in dispatches and
/// submissions, and the share of its GPU time in matmul (one more, profiled call).
#[derive(Clone, Debug, Default)]
pub struct Census {
    pub dispatches: usize,
    pub submissions: u64,
    /// Host ms of the counted call (see [`Row::host_ms`]).
    pub host_ms: f64,
    pub matmul_share: Option<f64>,
    pub profile: Option<String>,
}

pub fn census(gpu: &Gpu, mut f: impl FnMut() -> Result<()>) -> Result<Census> {
    let (d0, s0, h0) = (gpu.dispatched(), gpu.submissions(), gpu.host_ms());
    f()?;
    let (dispatches, submissions, host_ms) = (
        (gpu.dispatched() - d0) as usize,
        gpu.submissions() - s0,
        gpu.host_ms() - h0,
    );
    let (matmul_share, profile) = if gpu.caps.timestamp {
        share_of(&gpu.profiled(f)?.1)
    } else {
        (None, None)
    };
    Ok(Census {
        dispatches,
        submissions,
        host_ms,
        matmul_share,
        profile,
    })
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Smallest and largest of `v`.
fn range(v: &[f64]) -> [f64; 2] {
    v.iter()
        .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], &x| {
            [lo.min(x), hi.max(x)]
        })
}

/// Deterministic pseudo-random values in [-1, 1) (xorshift), so benchmarks need no RNG crate.
pub fn random_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// Median wall time (ms) of `runs` submissions of a graph that records `body` `reps` times,
/// divided by `reps`; one warm-up run first (pipelines, JIT, pool).
pub fn time_graph(
    gpu: &Arc<Gpu>,
    runs: usize,
    reps: usize,
    mut body: impl FnMut(&mut Graph) -> Result<()>,
) -> Result<f64> {
    let mut once = |reps: usize| -> Result<f64> {
        let mut g = gpu.graph();
        for _ in 0..reps {
            body(&mut g)?;
        }
        let t0 = Instant::now();
        g.submit()?;
        Ok(t0.elapsed().as_secs_f64() * 1e3 / reps as f64)
    };
    once(1)?;
    let mut v: Vec<f64> = (0..runs.max(1))
        .map(|_| once(reps))
        .collect::<Result<_>>()?;
    Ok(median(&mut v))
}

/// Picks repetitions so one timed submission takes roughly `target_ms`.
fn reps_for(est_ms: f64, target_ms: f64) -> usize {
    ((target_ms / est_ms.max(1e-3)).ceil() as usize).clamp(1, 200)
}

/// A fixed-width text line for a row.
pub fn format_row(r: &Row) -> String {
    let what = match (r.m, r.k, r.n, &r.shape) {
        (Some(m), Some(k), Some(n), _) => format!("{m}x{k}x{n}"),
        (_, _, _, Some(s)) => s.clone(),
        _ => String::new(),
    };
    let rate = match (r.gflops, r.gbps) {
        (Some(g), _) => format!("{g:8.1} GFLOP/s"),
        (_, Some(b)) => format!("{b:8.1} GB/s   "),
        _ => String::new(),
    };
    let mut extra = r
        .peak_share
        .map_or(String::new(), |s| format!("{:5.1}% of FMA peak", s * 100.0));
    if let Some([lo, hi]) = r.ms_range {
        extra.push_str(&format!(" (runs {lo:.1}–{hi:.1} ms)"));
    }
    if let Some(d) = r.dispatches {
        extra.push_str(&format!(" {d:4} dispatches"));
    }
    if let Some(s) = r.submissions.filter(|&s| s != 1) {
        extra.push_str(&format!(" ({s} submissions)"));
    }
    if let Some(h) = r.host_ms {
        extra.push_str(&format!(" host {h:.2} ms"));
    }
    if let Some(s) = r.matmul_share {
        extra.push_str(&format!(" {:4.0}% in matmul", s * 100.0));
    }
    if let (Some(v), Some(shape)) = (r.vs_matmul, &r.main_matmul) {
        extra.push_str(&format!(" {:4.0}% of matmul {shape}", v * 100.0));
    }
    if let Some(v) = r.vs_default {
        extra.push_str(&format!(" {v:.2}x the default's speed"));
    }
    if let Some(w) = r.weights.as_ref().filter(|w| *w != "f32") {
        extra.push_str(&format!(" {w} weights"));
    }
    if let (Some(g), Some(h)) = (r.gpu_mib, r.rss_mib) {
        extra.push_str(&format!(" gpu {g:.0} MiB, rss {h:.0} MiB"));
    }
    format!(
        "{:<34} {:<20} {:>10.1} ms {rate} {extra}",
        r.kernel, what, r.ms
    )
}

/// Median wall-clock ms of `runs` calls after one warm-up call, and the fastest and slowest.
pub fn time_fn(runs: usize, mut f: impl FnMut() -> Result<()>) -> Result<(f64, [f64; 2])> {
    f()?;
    let mut v = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t0 = Instant::now();
        f()?;
        v.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    Ok((median(&mut v), range(&v)))
}

/// [`row`] for a stage timed by [`time_fn`]: its median and the range of its runs.
fn timed_row(
    gpu: &Gpu,
    stage: &str,
    (ms, range): (f64, [f64; 2]),
    flops: Option<f64>,
    note: String,
) -> Row {
    Row {
        ms_range: Some(range),
        ..row(gpu, stage, ms, flops, note)
    }
}

fn row(gpu: &Gpu, stage: &str, ms: f64, flops: Option<f64>, note: String) -> Row {
    Row {
        kernel: stage.into(),
        shape: Some(note),
        ms,
        gflops: flops.map(|f| f / (ms * 1e6)),
        gpu_mib: Some(gpu_mib(gpu)),
        rss_mib: peak_rss_mib(),
        ..Row::on(gpu, "")
    }
}

#[cfg(test)]
mod tests {
    use super::Row;

    #[test]
    fn a_kept_last_layer_counts_only_the_rows_it_computes() {
        use crate::config::presets;
        let close = |a: f64, b: f64| assert!((a - b).abs() <= 1e-12 * b, "{a} vs {b}");
        let v = presets::tokenizer().m_former.vit;
        let (h, f, l) = (v.hidden as f64, v.intermediate as f64, v.layers as f64);
        // Per layer: QKV over all n rows; attention output, FFN and QKᵀ/PV over the q rows.
        let layer = |n: f64, q: f64| {
            2.0 * n * h * 3.0 * h + 2.0 * q * h * h + 2.0 * 2.0 * q * h * f + 2.0 * 2.0 * q * n * h
        };
        close(
            super::vit_flops_keep(&v, 2, 403, 8),
            2.0 * ((l - 1.0) * layer(403.0, 403.0) + layer(403.0, 8.0)),
        );
        close(super::vit_flops(&v, 1, 197), l * layer(197.0, 197.0));
        let c = presets::moto_gpt(true, 3);
        let g = &c.gpt;
        let (e, fi) = (g.n_embd as f64, g.n_inner as f64);
        let gl = |n: f64, q: f64| {
            2.0 * n * e * 3.0 * e + 2.0 * q * e * e + 4.0 * q * e * fi + 4.0 * q * n * e
        };
        let embeds = super::gpt_flops(&c, 237, 12) - g.n_layer as f64 * gl(237.0, 237.0);
        close(
            super::gpt_flops_keep(&c, 237, 12, 24),
            (g.n_layer as f64 - 1.0) * gl(237.0, 237.0) + gl(237.0, 24.0) + embeds,
        );
        assert!(super::gpt_flops_keep(&c, 237, 12, 24) < super::gpt_flops(&c, 237, 12));
    }

    /// `--json` rows carry the keys a comparison script reads; absent values are left out.
    #[test]
    fn json_rows_name_stage_ms_gflops_dispatches_and_adapter() {
        let r = Row {
            kernel: "mae (1 frame)".into(),
            ms: 2367.5,
            gflops: Some(52.0),
            dispatches: Some(172),
            adapter: "llvmpipe".into(),
            ..Row::default()
        };
        let v: serde_json::Value =
            serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(v["stage"], "mae (1 frame)");
        assert_eq!(v["ms"], 2367.5);
        assert_eq!(v["gflops"], 52.0);
        assert_eq!(v["dispatches"], 172);
        assert_eq!(v["adapter"], "llvmpipe");
        assert!(
            v.get("kernel").is_none() && v.get("host_ms").is_none() && v.get("ms_range").is_none(),
            "{v}"
        );
    }

    /// Each table's peak RSS starts from the RSS at its start, not from the process's peak.
    #[test]
    fn the_peak_rss_starts_again_with_each_table() {
        super::reset_peak_rss();
        let Some(start) = super::peak_rss_mib() else {
            return;
        };
        {
            let big = vec![1u8; 256 << 20];
            std::hint::black_box(&big);
        }
        let after = super::peak_rss_mib().unwrap();
        if after < start + 200.0 {
            eprintln!("skipped: /proc/self/clear_refs does not reset the peak here ({start} → {after} MiB)");
            return;
        }
        super::reset_peak_rss();
        let now = super::peak_rss_mib().unwrap();
        assert!(
            now < after - 200.0,
            "peak {now} MiB after the reset, {after} before"
        );
    }

    /// A stage row gives the fastest and slowest of its runs beside their median.
    #[test]
    fn stage_rows_carry_the_range_of_their_runs() {
        let runs = [812.0, 746.5, 790.25, 903.0, 760.0];
        assert_eq!(super::range(&runs), [746.5, 903.0]);
        let r = Row {
            kernel: "mae (1 frame)".into(),
            ms: super::median(&mut runs.clone()),
            ms_range: Some(super::range(&runs)),
            ..Row::default()
        };
        assert_eq!(r.ms, 790.25);
        let v: serde_json::Value =
            serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(v["ms_range"], serde_json::json!([746.5, 903.0]));
        let line = super::format_row(&r);
        assert!(
            line.contains(" 790.2 ms ") && line.contains("(runs 746.5–903.0 ms)"),
            "{line}"
        );
    }
}
