//! The memory a replay may take: what the host has left, lowered to what its memory cgroup has
//! left when it runs under a limit (a container, a systemd unit's `MemoryMax`, a test).

use std::path::PathBuf;

/// This process's own memory cgroup, v1 (the `memory` controller's hierarchy) or v2.
pub struct MemoryCgroup {
    pub dir: PathBuf,
    /// The names of its limit and usage files: `memory.limit_in_bytes` and
    /// `memory.usage_in_bytes` (v1), `memory.max` and `memory.current` (v2).
    pub limit: &'static str,
    pub usage: &'static str,
}

impl MemoryCgroup {
    /// The cgroup `/proc/self/cgroup` names: "4:memory:/a/b" (v1) or "0::/a/b" (v2); in a
    /// container's namespace the path is "/".
    pub fn own() -> Option<Self> {
        let own = std::fs::read_to_string("/proc/self/cgroup").ok()?;
        own.lines().find_map(|l| {
            let mut f = l.splitn(3, ':');
            let (_, controllers, path) = (f.next()?, f.next()?, f.next()?);
            let path = path.trim_start_matches('/');
            if controllers.split(',').any(|c| c == "memory") {
                Some(Self {
                    dir: PathBuf::from("/sys/fs/cgroup/memory").join(path),
                    limit: "memory.limit_in_bytes",
                    usage: "memory.usage_in_bytes",
                })
            } else if controllers.is_empty() && l.starts_with("0:") {
                Some(Self {
                    dir: PathBuf::from("/sys/fs/cgroup").join(path),
                    limit: "memory.max",
                    usage: "memory.current",
                })
            } else {
                None
            }
        })
    }

    /// What is left under its limit (one set only on an ancestor is not seen): the limit less
    /// the usage, less the page cache the kernel would drop first (`inactive_file`), as
    /// `docker stats` counts it. `None` without a limit.
    fn left(&self) -> Option<u64> {
        let read = |name: &str| std::fs::read_to_string(self.dir.join(name)).ok();
        let number = |text: Option<String>| text?.trim().parse::<u64>().ok();
        // v2's "max" does not parse: no limit.
        let limit = number(read(self.limit))?;
        let usage = number(read(self.usage)).unwrap_or(0);
        let inactive_file = read("memory.stat")
            .and_then(|s| {
                s.lines()
                    .find_map(|l| l.strip_prefix("inactive_file "))
                    .and_then(|v| v.trim().parse::<u64>().ok())
            })
            .unwrap_or(0);
        Some(limit.saturating_sub(usage.saturating_sub(inactive_file)))
    }
}

/// Bytes of memory this process may still take: Linux's `MemAvailable`, lowered to what its
/// memory cgroup has left; `None` where neither is known.
pub(crate) fn available() -> Option<u64> {
    let meminfo = std::fs::read_to_string("/proc/meminfo").ok()?;
    let kib: u64 = meminfo
        .lines()
        .find_map(|l| l.strip_prefix("MemAvailable:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    let host = kib * 1024;
    let left = MemoryCgroup::own().and_then(|c| c.left());
    Some(left.map_or(host, |left| left.min(host)))
}
