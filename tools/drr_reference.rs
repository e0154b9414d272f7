//! Compares our Siddon DRRs and projections with DiffDRR 0.6.1's on a reference directory.
//!
//! ```text
//! cargo run --release --example drr_reference -- ../shared/reference/drr-full data/cxr.nii.gz
//! ```
//! Prints one JSON line per case, then a summary line:
//! `{"cases": n, "max_rel_err": .., "mean_rel_err": .., "max_proj_err_px": .., "median_ms": ..}`.

use std::path::PathBuf;

use clap::Parser;
use rayemb_dev::reference;

/// Compare against DiffDRR reference DRRs.
#[derive(Parser)]
struct Args {
    /// A directory with volume.json and caseNN/ subdirectories.
    reference_dir: PathBuf,
    /// The CT the references were rendered from (NIfTI).
    ct: PathBuf,
    /// Timed renders per case.
    #[arg(long, default_value_t = 7)]
    reps: usize,
    /// Write our DRR of DiffDRR's rays for each case as `<dir>/<case>.npy`.
    #[arg(long)]
    dump: Option<PathBuf>,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    let vj = reference::volume_json(&args.reference_dir)?;
    let density = reference::diffdrr_density(&args.ct, &vj)?;
    let mut results = Vec::new();
    for dir in reference::case_dirs(&args.reference_dir)? {
        let case = reference::load_case(&dir)?;
        let r = reference::compare(&case, &density, args.reps)?;
        if let Some(dir) = &args.dump {
            let ours = reference::render_reference_rays(&case, &density)?;
            std::fs::create_dir_all(dir)?;
            npyz::to_file_1d(dir.join(format!("{}.npy", case.name)), ours)?;
        }
        println!("{}", serde_json::to_string(&r)?);
        results.push(r);
    }
    if results.is_empty() {
        return Err(format!("no caseNN directories in {}", args.reference_dir.display()).into());
    }
    let max = |f: fn(&reference::CaseResult) -> f64| results.iter().map(f).fold(0.0, f64::max);
    let mut ms: Vec<f64> = results.iter().map(|r| r.median_ms).collect();
    ms.sort_by(f64::total_cmp);
    let summary = serde_json::json!({
        "cases": results.len(),
        "max_rel_err": max(|r| r.max_rel_err),
        "mean_rel_err": results.iter().map(|r| r.mean_rel_err).sum::<f64>() / results.len() as f64,
        "max_proj_err_px": max(|r| r.max_proj_err_px),
        "median_ms": ms[ms.len() / 2],
    });
    println!("{summary}");
    Ok(())
}
