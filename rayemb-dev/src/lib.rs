//! Shared code of the rayemb workspace's examples, integration tests and benchmarks (not
//! published): readers for the peer implementations' reference data.
#![deny(missing_docs)]

pub mod c_arm;
pub mod eval_dev;
pub mod fuzz;
pub mod npy;
pub mod pnp_reference;
pub mod reference;

/// The error type of the dev helpers.
pub type DevError = Box<dyn std::error::Error + Send + Sync>;

/// The resident set of this process (bytes), from /proc (Linux; `None` elsewhere): the tests
/// that a file cannot exhaust memory, and that memory stays flat under load, read it.
pub fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    Some(statm.split_whitespace().nth(1)?.parse::<u64>().ok()? * 4096)
}

/// The peak resident set of this process so far (bytes, `VmHWM` from /proc; Linux, `None`
/// elsewhere): what a test reads to see the most an input made the process hold, even after it
/// was freed.
pub fn peak_resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    Some(line.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

/// The repository root (where `Cargo.toml` of the workspace lives, one level above this crate).
pub fn repo_root() -> std::path::PathBuf {
    let crate_dir = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    crate_dir.parent().map(std::path::Path::to_path_buf).unwrap_or(crate_dir)
}

/// The example CT `data/cxr.nii.gz` (fetched by `scripts/fetch-example-ct`), or
/// `$RAYEMB_DATA/cxr.nii.gz` when that variable is set.
pub fn example_ct_path(name: &str) -> std::path::PathBuf {
    match std::env::var_os("RAYEMB_DATA") {
        Some(dir) => std::path::PathBuf::from(dir).join(name),
        None => repo_root().join("data").join(name),
    }
}

/// The bone mask named on a command line: a mask file (`--mask M` or a positional argument: a
/// TotalSegmentator label map or a binary 0/1 mask, by [`rayemb::drr::Mask::bone_from_labels`]'s
/// rule; `hu:T` also means a threshold) or `--bone-hu T`; one of the two, not both.
pub fn bone_source(mask: Option<&str>, bone_hu: Option<f32>) -> Result<rayemb::drr::BoneSource, DevError> {
    match (mask, bone_hu) {
        (Some(_), Some(_)) => Err("give a bone mask file or --bone-hu, not both".into()),
        (Some(m), None) => Ok(m.parse()?),
        (None, Some(t)) if t.is_finite() => Ok(rayemb::drr::BoneSource::HuThreshold(t)),
        (None, Some(t)) => Err(format!("--bone-hu {t}: not a finite HU value").into()),
        (None, None) => Err("no bone mask: give a mask file (label map or 0/1) or --bone-hu T".into()),
    }
}

// The README's Rust examples compile as doctests here (a crate that is never published, so
// that the path outside its package is fine), so that they stay true.
#[cfg(doctest)]
#[doc = include_str!("../../README.md")]
struct ReadmeDoctests;
