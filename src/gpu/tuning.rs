//! Kernel choices measured once on the adapter in use and kept on disk, so a later process on
//! the same machine reads them instead of measuring again.
//!
//! One adapter name can hide different hardware: lavapipe reports `llvmpipe (LLVM 15.0.6, 256
//! bits)` on every x86 host, and its kernels run at different shares of the host's peak on
//! different CPUs. So an entry is keyed by what is measured, the adapter and its driver, the
//! host CPU and this crate's version (kernels change between versions).
//!
//! The file is `MOTO_TUNE_CACHE`, else `$XDG_CACHE_HOME/moto/tuning.json`, else
//! `~/.cache/moto/tuning.json`: a JSON object of key → number. `MOTO_TUNE=0` (or
//! `KernelOverrides::tune_off`) measures nothing and keeps every default. A file that cannot be
//! read or written only costs a measurement.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Mutex;

#[derive(Default)]
pub(crate) struct Tuning {
    /// Values measured or read in this process (`None`: the measurement failed), by what was
    /// measured: the rest of the key is this device's.
    known: Mutex<HashMap<String, Option<f64>>>,
    /// The adapter, host and version part of every key (see [`super::Gpu::tuning_key`]).
    suffix: std::sync::OnceLock<String>,
}

/// The cache file (see the module docs); `None` where no folder is known.
pub fn cache_file() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("MOTO_TUNE_CACHE").filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    let base = std::env::var_os("XDG_CACHE_HOME")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME")
                .filter(|p| !p.is_empty())
                .map(|h| PathBuf::from(h).join(".cache"))
        })?;
    Some(base.join("moto").join("tuning.json"))
}

/// The host CPU's model name (Linux), which lavapipe's speed depends on.
fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

fn read_file(path: &std::path::Path) -> serde_json::Map<String, serde_json::Value> {
    std::fs::read(path)
        .ok()
        .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
        .and_then(|v| v.as_object().cloned())
        .unwrap_or_default()
}

/// Adds `key` → `value` to the file (written to a temporary file and renamed, so a reader
/// never sees half a file; two saves at once keep the later one's entry).
fn save(path: &std::path::Path, key: &str, value: f64) -> std::io::Result<()> {
    let mut map = read_file(path);
    map.insert(key.to_string(), serde_json::Value::from(value));
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    // One temporary name per save: two devices of one process may save at the same moment.
    static SAVES: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = SAVES.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let tmp = path.with_extension(format!("tmp{}.{n}", std::process::id()));
    std::fs::write(
        &tmp,
        serde_json::to_vec_pretty(&serde_json::Value::Object(map))?,
    )?;
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

impl super::Gpu {
    /// The full cache key of `what` on this adapter and host.
    pub fn tuning_key(&self, what: &str) -> String {
        let i = &self.info;
        let suffix = self.tuning.suffix.get_or_init(|| {
            format!(
                "{} | {} {} | {} | moto {}",
                i.name,
                i.driver,
                i.driver_info,
                cpu_model(),
                env!("CARGO_PKG_VERSION")
            )
        });
        format!("{what} | {suffix}")
    }

    /// The value of `what` if this process has measured or read it already (kernel choices
    /// made while recording: they never measure).
    pub fn tuned_known(&self, what: &str) -> Option<f64> {
        if self.overrides.tune_off {
            return None;
        }
        self.tuning
            .known
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(what)
            .copied()
            .flatten()
    }

    /// The value of `what` known to this process, else the one in the cache file `file`;
    /// measures nothing (`moto info`).
    pub fn tuned_stored(&self, file: Option<&std::path::Path>, what: &str) -> Option<f64> {
        if let Some(v) = self
            .tuning
            .known
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(what)
        {
            return *v;
        }
        let key = self.tuning_key(what);
        file.and_then(|f| read_file(f).get(&key).and_then(|v| v.as_f64()))
            .filter(|v| v.is_finite())
    }

    /// The value of `what` measured on this adapter: from this process, else from the cache
    /// file `file`, else `measure()` (saved to the file). `None` where the measurement fails
    /// (the caller keeps its default). Callers check `KernelOverrides::tune_off` first.
    pub fn tuned_in(
        &self,
        file: Option<&std::path::Path>,
        what: &str,
        measure: impl FnOnce() -> crate::Result<f64>,
    ) -> Option<f64> {
        if let Some(v) = self
            .tuning
            .known
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(what)
        {
            return *v; // a failed measurement too: not repeated
        }
        // Not measured under the lock: a measurement records and submits graphs of its own.
        let value = self.tuned_stored(file, what).or_else(|| {
            let v = measure().ok().filter(|v| v.is_finite())?;
            if let Some(f) = file {
                let key = self.tuning_key(what);
                if let Err(e) = save(f, &key, v) {
                    eprintln!(
                        "moto: could not keep the measured `{what}` in {}: {e}",
                        f.display()
                    );
                }
            }
            Some(v)
        });
        *self
            .tuning
            .known
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .entry(what.to_string())
            .or_insert(value)
    }
}

#[cfg(test)]
mod tests {
    use super::{read_file, save};

    #[test]
    fn entries_survive_a_round_trip_and_a_bad_file_reads_as_empty() {
        let dir = std::env::temp_dir().join(format!("moto-tuning-test-{}", std::process::id()));
        let f = dir.join("sub/tuning.json");
        save(&f, "a | x", 0.5).unwrap();
        save(&f, "b | y", 2.0).unwrap();
        let m = read_file(&f);
        assert_eq!(
            (m["a | x"].as_f64(), m["b | y"].as_f64()),
            (Some(0.5), Some(2.0))
        );
        std::fs::write(&f, b"{ not json").unwrap();
        assert!(read_file(&f).is_empty());
        save(&f, "c", 1.0).unwrap(); // a broken file is replaced, not a reason to fail
        assert_eq!(read_file(&f).len(), 1);
        // A measured cost reads back with every bit (serde_json's default parse is one ulp off
        // for about one value in nine, this one among them).
        save(&f, "d", 0.41841029086093573).unwrap();
        assert_eq!(
            read_file(&f)["d"].as_f64().map(f64::to_bits),
            Some(0.41841029086093573f64.to_bits())
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn saves_at_the_same_moment_in_one_process_all_land_a_whole_file() {
        // Devices of one process (the tests open them side by side) may save at once.
        let dir = std::env::temp_dir().join(format!("moto-tuning-race-{}", std::process::id()));
        let f = dir.join("tuning.json");
        let results: Vec<std::io::Result<()>> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..8)
                .map(|i| {
                    let f = &f;
                    s.spawn(move || {
                        (0..20).try_for_each(|j| save(f, &format!("k{i}.{j}"), j as f64))
                    })
                })
                .collect();
            handles.into_iter().map(|h| h.join().unwrap()).collect()
        });
        assert!(results.iter().all(|r| r.is_ok()), "{results:?}");
        assert!(!read_file(&f).is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
