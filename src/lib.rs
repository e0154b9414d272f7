//! Shared code of the rayemb workspace's examples, integration tests and benchmarks (not
//! published): readers for the peer implementations' reference data.
#![deny(missing_docs)]

pub mod eval_dev;
pub mod npy;
pub mod pnp_reference;
pub mod reference;

/// The error type of the dev helpers.
pub type DevError = Box<dyn std::error::Error + Send + Sync>;

/// The repository root (where `Cargo.toml` of the workspace lives).
pub fn repo_root() -> std::path::PathBuf {
    std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The example CT `data/cxr.nii.gz` (fetched by `scripts/fetch-example-ct`), or
/// `$RAYEMB_DATA/cxr.nii.gz` when that variable is set.
pub fn example_ct_path(name: &str) -> std::path::PathBuf {
    match std::env::var_os("RAYEMB_DATA") {
        Some(dir) => std::path::PathBuf::from(dir).join(name),
        None => repo_root().join("data").join(name),
    }
}
