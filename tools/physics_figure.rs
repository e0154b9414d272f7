//! A figure: views of a benchmark as DiffDRR rendered them beside the same views as the physical
//! simulator renders them (`make_physics_set`), each panel windowed to its own 1st-99th
//! percentiles and resampled to 256 px, one row per view. Prints to stderr each view's NCC
//! between its two panels, and with the simulated panel mirrored and flipped: the first
//! highest says the two renderers agree on the geometry.
//!
//! ```text
//! cargo run --release --example physics_figure -- ../shared/eval-vhf data/physics/eval-vhf \
//!     --cases case000,case001 --out results/physics/side-by-side.png
//! ```

use std::path::PathBuf;

use clap::Parser;
use rayemb::image::{Image, PngOptions, Window, XrayFile};

#[derive(Parser)]
struct Args {
    /// The DiffDRR benchmark.
    diffdrr: PathBuf,
    /// The same views rendered by `make_physics_set`.
    physics: PathBuf,
    /// The views, comma-separated.
    #[arg(long, value_delimiter = ',')]
    cases: Vec<String>,
    /// The PNG to write.
    #[arg(long)]
    out: PathBuf,
}

fn windowed(image: &Image, size: usize) -> Result<Vec<f32>, rayemb_dev::DevError> {
    let small = image.resampled(size, size)?;
    let mut sorted = small.data().to_vec();
    sorted.sort_by(f32::total_cmp);
    let (lo, hi) = (sorted[sorted.len() / 100], sorted[sorted.len() * 99 / 100]);
    Ok(small.data().iter().map(|v| ((v - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0)).collect())
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    const S: usize = 256;
    let (rows, cols) = (args.cases.len() * S, 2 * S + 8);
    let mut canvas = vec![1.0f32; rows * cols];
    for (k, case) in args.cases.iter().enumerate() {
        let a = windowed(&XrayFile::read(args.diffdrr.join(case).join("image.npy"))?.image, S)?;
        let b = windowed(&XrayFile::read(args.physics.join(case).join("image.png"))?.image, S)?;
        let ncc = |x: &[f32], y: &[f32]| -> f64 {
            let n = x.len() as f64;
            let (mx, my) = (x.iter().map(|v| *v as f64).sum::<f64>() / n, y.iter().map(|v| *v as f64).sum::<f64>() / n);
            let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
            for (a, b) in x.iter().zip(y) {
                let (a, b) = (*a as f64 - mx, *b as f64 - my);
                sxy += a * b;
                sxx += a * a;
                syy += b * b;
            }
            sxy / (sxx * syy).sqrt().max(1e-12)
        };
        let mirrored: Vec<f32> = (0..S * S).map(|i| b[(i / S) * S + (S - 1 - i % S)]).collect();
        let flipped: Vec<f32> = (0..S * S).map(|i| b[(S - 1 - i / S) * S + i % S]).collect();
        eprintln!(
            "{case}: ncc {:.3}, mirrored {:.3}, flipped {:.3}",
            ncc(&a, &b),
            ncc(&a, &mirrored),
            ncc(&a, &flipped)
        );
        for r in 0..S {
            for c in 0..S {
                canvas[(k * S + r) * cols + c] = a[r * S + c];
                canvas[(k * S + r) * cols + S + 8 + c] = b[r * S + c];
            }
        }
    }
    if let Some(dir) = args.out.parent() {
        std::fs::create_dir_all(dir)?;
    }
    Image::new(rows, cols, canvas)?
        .save_png(&args.out, &PngOptions::default().with_window(Window::Range { lo: 0.0, hi: 1.0 }))?;
    Ok(())
}
