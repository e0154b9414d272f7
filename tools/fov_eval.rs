//! How well the field of view is found in the pixels (`Xray::with_detected_fov`) on benchmarks
//! that record theirs (`make_physics_set`): per view, the circle's centre and radius errors,
//! the collimated rectangle's edge errors, and the share of the recorded field left out.
//!
//! ```text
//! cargo run --release --example fov_eval -- data/physics/eval-dev data/physics/eval-vhf
//! ```
//! One JSON line per view, then a summary per set.

use std::path::PathBuf;

use clap::Parser;
use rayemb_dev::eval_dev::EvalDev;

#[derive(Parser)]
struct Args {
    /// Benchmarks with recorded fields of view.
    sets: Vec<PathBuf>,
}

fn main() -> Result<(), rayemb_dev::DevError> {
    let args = Args::parse();
    for set in &args.sets {
        let eval = EvalDev::open(set)?;
        let (mut circles, mut circles_found, mut circle_ok, mut false_circles) = (0, 0, 0, 0);
        let (mut rects, mut rect_ok, mut lost) = (0, 0, Vec::new());
        let (mut open, mut false_blades) = (0, 0);
        for case in eval.cases() {
            let case = case?;
            let (h, w) = (case.image.height(), case.image.width());
            let given = case.xray(false)?;
            let found = given.clone().with_detected_fov()?;
            // Blades found where none were recorded (edges of the anatomy taken for a blade).
            let lines = given.intensity().to_line_integrals(given.image(), None)?;
            let (detected, _) = rayemb::image::detect_fov(given.image(), &lines)?;
            if case.meta.fov_rect.is_none() {
                open += 1;
                false_blades += usize::from(detected.blades != [0, h, 0, w]);
            }
            let truth = case.xray(true)?;
            let (wf, wt) = (found.fov().weights(h, w)?, truth.fov().weights(h, w)?);
            // The share of the recorded field that the found one leaves out.
            let inside = wt.data().iter().filter(|v| **v >= 0.5).count();
            let dropped = wt.data().iter().zip(wf.data()).filter(|(t, f)| **t >= 0.5 && **f < 0.5).count();
            lost.push(dropped as f64 / inside.max(1) as f64);
            let circle_err = match (case.meta.fov_circle, found.fov().circle) {
                (Some([u, v, r]), Some(c)) => {
                    circles += 1;
                    circles_found += 1;
                    let e = ((c.u - u).hypot(c.v - v), (c.radius - r).abs());
                    if e.0 <= 2.0 && e.1 <= 2.0 {
                        circle_ok += 1;
                    }
                    Some(e)
                }
                (Some(_), None) => {
                    circles += 1;
                    None
                }
                (None, Some(_)) => {
                    false_circles += 1;
                    None
                }
                (None, None) => None,
            };
            // Blades: the found mask's inside rectangle against the recorded one, where recorded.
            let rect_err = case.meta.fov_rect.map(|[t, b, l, r]| {
                rects += 1;
                let inside = |row: usize, col: usize| wf.get(row, col) >= 0.5;
                let (cr, cc) = ((t + b) / 2, (l + r) / 2);
                let first = |range: Vec<usize>, at: &dyn Fn(usize) -> bool| range.into_iter().find(|k| at(*k));
                let top = first((0..h).collect(), &|k| inside(k, cc)).unwrap_or(h);
                let bottom = first((0..h).rev().collect(), &|k| inside(k, cc)).map_or(0, |k| k + 1);
                let left = first((0..w).collect(), &|k| inside(cr, k)).unwrap_or(w);
                let right = first((0..w).rev().collect(), &|k| inside(cr, k)).map_or(0, |k| k + 1);
                let e =
                    [top as i64 - t as i64, bottom as i64 - b as i64, left as i64 - l as i64, right as i64 - r as i64];
                // A found edge inside the recorded one (plateau masking beside the blade) is safe.
                if e[0] >= -2 && e[1] <= 2 && e[2] >= -2 && e[3] <= 2 {
                    rect_ok += 1;
                }
                e
            });
            println!(
                "{}",
                serde_json::json!({"case": case.name, "circle_err_px": circle_err, "rect_err_px": rect_err, "field_lost": lost.last()})
            );
        }
        lost.sort_by(f64::total_cmp);
        println!(
            "{}",
            serde_json::json!({
                "set": set, "views": eval.len(), "circles": circles, "circles_found": circles_found,
                "circles_within_2px": circle_ok, "false_circles": false_circles, "collimated": rects,
                "blades_covered_within_2px": rect_ok, "uncollimated": open, "false_blades": false_blades,
                "median_field_lost": lost[lost.len() / 2], "max_field_lost": lost[lost.len() - 1],
            })
        );
    }
    Ok(())
}
