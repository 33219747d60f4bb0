//! The host's data cache sizes, for the GEMM's blocking
//! (`CpuFeatures::with_caches`, issue 21): CPUID's deterministic cache
//! parameters on x86-64 (leaf 4 on Intel, leaf 0x8000_001D on AMD, which
//! reports nothing in leaf 4), else Linux sysfs. They change speed only,
//! never results, so anything unreadable is reported as unknown (0).

/// One cache as a descriptor reports it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CacheLevel {
    /// 1, 2, 3...
    pub level: u32,
    /// Holds data (a data or a unified cache, not an instruction cache).
    pub data: bool,
    /// Bytes.
    pub bytes: usize,
}

/// `[L1d, L2, L3]` in bytes from a list of caches (0 for a level with no
/// data cache). Where a level is reported twice, the larger counts.
pub fn data_cache_sizes(caches: &[CacheLevel]) -> [usize; 3] {
    let mut out = [0usize; 3];
    for c in caches.iter().filter(|c| c.data) {
        if let Some(slot) = (c.level as usize).checked_sub(1).and_then(|i| out.get_mut(i)) {
            *slot = (*slot).max(c.bytes);
        }
    }
    out
}

/// Decode one CPUID cache descriptor (leaf 4 / 0x8000_001D, registers
/// EAX, EBX, ECX): type in `EAX[4:0]` (0 = no more caches, 1 data, 2
/// instruction, 3 unified), level in `EAX[7:5]`, and the size as
/// ways x partitions x line size x sets, each field stored minus one
/// (`EBX[31:22]`, `EBX[21:12]`, `EBX[11:0]`, ECX). `None` ends the list.
pub fn decode_cpuid_descriptor(eax: u32, ebx: u32, ecx: u32) -> Option<CacheLevel> {
    let kind = eax & 0x1f;
    if kind == 0 {
        return None;
    }
    let ways = (ebx >> 22 & 0x3ff) as usize + 1;
    let partitions = (ebx >> 12 & 0x3ff) as usize + 1;
    let line = (ebx & 0xfff) as usize + 1;
    let sets = ecx as usize + 1;
    let bytes = ways.saturating_mul(partitions).saturating_mul(line).saturating_mul(sets);
    Some(CacheLevel { level: eax >> 5 & 0x7, data: kind == 1 || kind == 3, bytes })
}

/// Parse a sysfs size such as `32K`, `512K`, `32768K` or `1M` (bytes).
pub fn parse_sysfs_size(s: &str) -> Option<usize> {
    let s = s.trim();
    let units = [('K', 1usize << 10), ('k', 1 << 10), ('M', 1 << 20), ('m', 1 << 20), ('G', 1 << 30), ('g', 1 << 30)];
    let (num, mult) = units.iter().find_map(|&(u, m)| s.strip_suffix(u).map(|n| (n, m))).unwrap_or((s, 1));
    num.parse::<usize>().ok()?.checked_mul(mult)
}

#[cfg(target_arch = "x86_64")]
fn cpuid_caches() -> Vec<CacheLevel> {
    use std::arch::x86_64::__cpuid_count;
    // A leaf exists when the maximum leaf of its range reaches it.
    let basic_max = __cpuid_count(0, 0).eax;
    let ext_max = __cpuid_count(0x8000_0000, 0).eax;
    for (leaf, max) in [(4u32, basic_max), (0x8000_001D, ext_max)] {
        if max < leaf {
            continue;
        }
        // At most 16 descriptors: a CPU that never reports "no more"
        // cannot loop this forever.
        let list: Vec<CacheLevel> = (0..16)
            .map(|sub| __cpuid_count(leaf, sub))
            .map_while(|r| decode_cpuid_descriptor(r.eax, r.ebx, r.ecx))
            .collect();
        if !list.is_empty() {
            return list;
        }
    }
    Vec::new()
}

#[cfg(not(target_arch = "x86_64"))]
fn cpuid_caches() -> Vec<CacheLevel> {
    Vec::new()
}

/// The caches of CPU 0 as Linux lists them (`/sys/devices/system/cpu/cpu0/cache/index*`).
fn sysfs_caches() -> Vec<CacheLevel> {
    let dir = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache");
    let read = |p: std::path::PathBuf| std::fs::read_to_string(p).ok();
    (0..16)
        .map_while(|i| {
            let d = dir.join(format!("index{i}"));
            let level = read(d.join("level"))?.trim().parse().ok()?;
            let kind = read(d.join("type"))?;
            let bytes = parse_sysfs_size(&read(d.join("size"))?)?;
            Some(CacheLevel { level, data: matches!(kind.trim(), "Data" | "Unified"), bytes })
        })
        .collect()
}

/// `[L1d, L2, L3]` of the host in bytes (0 where unknown).
pub fn host_caches() -> [usize; 3] {
    let from_cpuid = data_cache_sizes(&cpuid_caches());
    if from_cpuid[0] != 0 {
        return from_cpuid;
    }
    data_cache_sizes(&sysfs_caches())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)] // tests: a failed unwrap is a failed test
mod tests {
    use super::*;

    /// Descriptors built by hand from the field layout (Intel SDM, CPUID
    /// leaf 4; AMD APM, leaf 0x8000_001D).
    #[test]
    fn cpuid_descriptors_decode() {
        // Zen 3 L1d: data, level 1, 8 ways, 1 partition, 64-byte lines, 64 sets = 32 KiB.
        let l1 = decode_cpuid_descriptor(1 | 1 << 5, 7 << 22 | 63, 63);
        assert_eq!(l1, Some(CacheLevel { level: 1, data: true, bytes: 32 << 10 }));
        // Zen 3 L2: unified, level 2, 8 ways, 1024 sets = 512 KiB.
        let l2 = decode_cpuid_descriptor(3 | 2 << 5, 7 << 22 | 63, 1023);
        assert_eq!(l2, Some(CacheLevel { level: 2, data: true, bytes: 512 << 10 }));
        // An instruction cache is no data cache.
        let l1i = decode_cpuid_descriptor(2 | 1 << 5, 7 << 22 | 63, 63).unwrap();
        assert!(!l1i.data);
        // Type 0 ends the list.
        assert_eq!(decode_cpuid_descriptor(0, 0xffff_ffff, 0xffff_ffff), None);
        // 16-way, 2 partitions, 64-byte lines, 2048 sets: 4 MiB.
        let big = decode_cpuid_descriptor(3 | 3 << 5, 15 << 22 | 1 << 12 | 63, 2047).unwrap();
        assert_eq!(big.bytes, 4 << 20);
    }

    #[test]
    fn levels_and_sizes() {
        let c = |level, data, bytes| CacheLevel { level, data, bytes };
        let list = [c(1, true, 32 << 10), c(1, false, 32 << 10), c(2, true, 512 << 10), c(3, true, 32 << 20)];
        assert_eq!(data_cache_sizes(&list), [32 << 10, 512 << 10, 32 << 20]);
        // Level 0 or 4 are ignored; no L3 reads as 0.
        assert_eq!(data_cache_sizes(&[c(0, true, 1), c(4, true, 1), c(2, true, 7)]), [0, 7, 0]);
        assert_eq!(parse_sysfs_size("32K\n"), Some(32 << 10));
        assert_eq!(parse_sysfs_size("32768K"), Some(32 << 20));
        assert_eq!(parse_sysfs_size("2M"), Some(2 << 20));
        assert_eq!(parse_sysfs_size("512"), Some(512));
        assert_eq!(parse_sysfs_size("K"), None);
        assert_eq!(parse_sysfs_size(""), None);
        assert_eq!(parse_sysfs_size("x1K"), None);
    }
}
