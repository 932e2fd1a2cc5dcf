//! lavapipe's compute threads, one per CPU. llvmpipe runs a dispatch's workgroups on a pool of
//! `LP_NUM_THREADS` threads (one per CPU by default) that sleep between dispatches. Linux wakes
//! a sleeping thread on the CPU of the thread that wakes it, so on a 2-vCPU VM both workers
//! woke on one CPU for most dispatches and a matmul ran at one thread's speed (BENCHMARKS.md,
//! "lavapipe threads"). So where a [`Gpu`](crate::Gpu) opens a CPU adapter, the compute threads
//! its driver started are pinned round-robin to the CPUs this process may run on;
//! [`GpuOptions::no_pin`](crate::GpuOptions::no_pin) leaves them to the scheduler. Linux only;
//! elsewhere nothing is pinned.

use std::collections::BTreeSet;

/// Held by [`Gpu::new`](crate::Gpu::new) while it opens a device, from its snapshot of the
/// threads to the pinning: where two devices open at once in one process (the tests open them
/// side by side), the threads new since the snapshot would be both drivers', and the workers
/// picked out of them could be the other device's or a thread that names itself later (a
/// shader-cache thread, which then widens its own affinity again: seen as a third "pinned"
/// thread on CPUs 0-1).
pub fn opening() -> std::sync::MutexGuard<'static, ()> {
    static OPENING: std::sync::Mutex<()> = std::sync::Mutex::new(());
    OPENING.lock().unwrap_or_else(|e| e.into_inner())
}

/// This process's thread ids (empty where /proc is not readable).
fn threads() -> BTreeSet<u32> {
    std::fs::read_dir("/proc/self/task")
        .map(|d| {
            d.filter_map(|e| e.ok()?.file_name().to_str()?.parse().ok())
                .collect()
        })
        .unwrap_or_default()
}

/// The threads of this process before a driver starts its own, and a thread id given out just
/// before them: ids are handed out in turn up to `pid_max` (32768 on the CI machines) and then
/// from the bottom again, so the order in which threads started is their order counted from
/// that id, not their order as numbers (a device opened as ids wrapped found one worker of two).
pub struct Snapshot {
    threads: BTreeSet<u32>,
    mark: u32,
    /// The name of the thread taking it, which the driver's workers inherit.
    opener: String,
}

/// Takes a [`Snapshot`] on the thread that opens the device.
pub fn snapshot() -> Snapshot {
    let opener = std::fs::read_to_string("/proc/thread-self/comm")
        .map(|s| s.trim().to_string())
        .unwrap_or_default();
    Snapshot {
        mark: fresh_tid(),
        threads: threads(),
        opener,
    }
}

/// The id of a thread started and ended now (0 where unknown).
fn fresh_tid() -> u32 {
    std::thread::spawn(|| {
        std::fs::read_link("/proc/thread-self")
            .ok()
            .and_then(|p| p.file_name()?.to_str()?.parse().ok())
    })
    .join()
    .ok()
    .flatten()
    .unwrap_or(0)
}

/// `ids` in the order they were handed out after `mark`, ids wrapping at `pid_max`.
fn in_start_order(mut ids: Vec<(u32, String)>, mark: u32, pid_max: u32) -> Vec<(u32, String)> {
    ids.sort_by_key(|(t, _)| (*t as u64 + pid_max as u64 - mark as u64) % pid_max.max(1) as u64);
    ids
}

fn pid_max() -> u32 {
    std::fs::read_to_string("/proc/sys/kernel/pid_max")
        .ok()
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or(u32::MAX)
}

/// The threads started since `before`, once each has run (or after 500 ms): a rasterizer names
/// itself `llvmpipe-N` when it first runs, and one still waiting for a CPU, under the opener's
/// name, would pass for a compute worker (on a loaded host a device pinned one rasterizer and
/// one worker in 4 of 10 openings).
fn started_since(before: &Snapshot) -> Vec<u32> {
    let deadline = std::time::Instant::now() + std::time::Duration::from_millis(500);
    loop {
        let new: Vec<u32> = threads().difference(&before.threads).copied().collect();
        if new.iter().all(|&t| has_run(t)) || std::time::Instant::now() >= deadline {
            return new;
        }
        std::thread::sleep(std::time::Duration::from_micros(200));
    }
}

/// Whether thread `tid` has been on a CPU (its schedstat: ns run, ns waited, time slices); one
/// that has ended, or whose schedstat is not readable, counts as run.
fn has_run(tid: u32) -> bool {
    std::fs::read_to_string(format!("/proc/self/task/{tid}/schedstat")).map_or(true, |s| {
        s.split_whitespace().nth(2).is_none_or(|n| n != "0")
    })
}

fn name(tid: u32) -> String {
    std::fs::read_to_string(format!("/proc/self/task/{tid}/comm"))
        .map(|s| s.trim().to_string())
        .unwrap_or_default()
}

/// Of the threads started since the snapshot (ids and names, in the order they started),
/// llvmpipe's compute workers: as many as it has rasterizer threads (named `llvmpipe-N`,
/// started just before them with the same count), the threads after the last of those that
/// bear the name of the thread that opened the device, `opener`, as the workers inherit it
/// (the shader cache's thread is `<name>:disk$N`; a thread that another thread of the
/// application started meanwhile has that thread's name). An empty `opener` (not readable)
/// matches any name but those.
fn compute_workers(new: &[(u32, String)], opener: &str) -> Vec<u32> {
    let rasterizer = |n: &String| n.starts_with("llvmpipe-");
    let rasterizers = new.iter().filter(|(_, n)| rasterizer(n)).count();
    let Some(last) = new.iter().rposition(|(_, n)| rasterizer(n)) else {
        return Vec::new();
    };
    let inherited =
        |n: &String| !rasterizer(n) && !n.contains(':') && (opener.is_empty() || n == opener);
    new[last + 1..]
        .iter()
        .filter(|(_, n)| inherited(n))
        .map(|(t, _)| *t)
        .take(rasterizers)
        .collect()
}

/// What [`pin_new_workers`] did.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Pinned {
    /// Compute threads pinned (their ids), and the CPUs they were spread over.
    pub threads: Vec<u32>,
    pub cpus: usize,
    /// Why nothing was pinned, where nothing was.
    pub skipped: Option<&'static str>,
}

impl std::fmt::Display for Pinned {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.skipped {
            Some(why) => write!(f, "left to the scheduler ({why})"),
            None => write!(
                f,
                "{} compute threads pinned one per CPU over {} CPUs",
                self.threads.len(),
                self.cpus
            ),
        }
    }
}

/// Pins llvmpipe's compute threads started since `before` (see the module docs).
pub fn pin_new_workers(before: &Snapshot) -> Pinned {
    let new: Vec<(u32, String)> = started_since(before)
        .into_iter()
        .map(|t| (t, name(t)))
        .collect();
    let workers = compute_workers(&in_start_order(new, before.mark, pid_max()), &before.opener);
    if workers.is_empty() {
        return Pinned {
            skipped: Some("no compute threads found"),
            ..Pinned::default()
        };
    }
    pin(&workers)
}

#[cfg(target_os = "linux")]
fn pin(workers: &[u32]) -> Pinned {
    // SAFETY: cpu_set_t is plain data; sched_getaffinity fills it for this process (pid 0).
    let mut allowed: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    if unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut allowed) }
        != 0
    {
        return Pinned {
            skipped: Some("the process's CPUs could not be read"),
            ..Pinned::default()
        };
    }
    // SAFETY: CPU_ISSET reads a bit of the set just filled, for indices within its size.
    let cpus: Vec<usize> = (0..libc::CPU_SETSIZE as usize)
        .filter(|&c| unsafe { libc::CPU_ISSET(c, &allowed) })
        .collect();
    if cpus.len() < 2 {
        return Pinned {
            skipped: Some("one CPU"),
            ..Pinned::default()
        };
    }
    let mut threads = Vec::new();
    for (i, &tid) in workers.iter().enumerate() {
        // SAFETY: a zeroed set with one bit set, passed with its size for a thread of this
        // process; a thread that has ended since is an error, not undefined behaviour.
        let mut one: libc::cpu_set_t = unsafe { std::mem::zeroed() };
        unsafe { libc::CPU_SET(cpus[i % cpus.len()], &mut one) };
        if unsafe {
            libc::sched_setaffinity(
                tid as libc::pid_t,
                std::mem::size_of::<libc::cpu_set_t>(),
                &one,
            )
        } == 0
        {
            threads.push(tid);
        }
    }
    let skipped = threads
        .is_empty()
        .then_some("the threads could not be pinned");
    Pinned {
        threads,
        cpus: cpus.len().min(workers.len()),
        skipped,
    }
}

#[cfg(not(target_os = "linux"))]
fn pin(_: &[u32]) -> Pinned {
    Pinned {
        skipped: Some("not Linux"),
        ..Pinned::default()
    }
}

#[cfg(test)]
mod tests {
    use super::{compute_workers, in_start_order};

    #[test]
    fn the_workers_are_the_unnamed_threads_after_the_rasterizers() {
        let t = |v: &[(u32, &str)]| {
            v.iter()
                .map(|&(t, n)| (t, n.to_string()))
                .collect::<Vec<_>>()
        };
        // As one device opens: a queue thread, 2 rasterizers, 2 workers, the cache thread.
        let one = t(&[
            (16, "moto"),
            (17, "llvmpipe-0"),
            (18, "llvmpipe-1"),
            (19, "moto"),
            (20, "moto"),
            (21, "moto:disk$0"),
        ]);
        assert_eq!(compute_workers(&one, "moto"), [19, 20]);
        // No rasterizers (another driver): nothing.
        assert!(compute_workers(&t(&[(5, "moto"), (6, "moto")]), "moto").is_empty());
        // Another thread started later than the workers is not taken.
        let more = t(&[(17, "llvmpipe-0"), (19, "w"), (30, "w")]);
        assert_eq!(compute_workers(&more, "w"), [19]);
        // A thread of the application's own, started between the rasterizers and the workers
        // by another of its threads, is not taken for a worker.
        let app = t(&[
            (17, "llvmpipe-0"),
            (18, "llvmpipe-1"),
            (19, "ros-spinner"),
            (20, "moto"),
            (21, "moto"),
        ]);
        assert_eq!(compute_workers(&app, "moto"), [20, 21]);
        // Where the opener's name could not be read, any name but the rasterizers' and the
        // cache thread's.
        assert_eq!(compute_workers(&one, ""), [19, 20]);
    }

    #[test]
    fn thread_ids_count_on_past_pid_max_from_the_bottom() {
        let t = |v: &[(u32, &str)]| {
            v.iter()
                .map(|&(t, n)| (t, n.to_string()))
                .collect::<Vec<_>>()
        };
        // Ids wrapped at 32768 between the rasterizers and the workers.
        let new = t(&[
            (5, "moto"),
            (6, "moto"),
            (7, "moto:disk$0"),
            (32765, "moto"),
            (32766, "llvmpipe-0"),
            (32767, "llvmpipe-1"),
        ]);
        let ordered = in_start_order(new, 32764, 32768);
        assert_eq!(
            ordered.iter().map(|(t, _)| *t).collect::<Vec<_>>(),
            [32765, 32766, 32767, 5, 6, 7]
        );
        assert_eq!(compute_workers(&ordered, "moto"), [5, 6]);
        // Without a wrap the order is the ids'.
        let plain = in_start_order(
            t(&[
                (20, "moto"),
                (18, "llvmpipe-1"),
                (17, "llvmpipe-0"),
                (19, "moto"),
            ]),
            16,
            32768,
        );
        assert_eq!(compute_workers(&plain, "moto"), [19, 20]);
    }
}
