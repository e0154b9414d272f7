//! [`Refiner::start`]: a refinement run level by level and then finished is the one
//! [`Refiner::refine_masked`] runs, bit for bit, and the score starts compare by before any is
//! finished ([`RefineRun::best_similarity`]) is the one the finished refinement reports but
//! after a depth search, which runs only when a run is finished; a depth search at a binning of
//! its own.

mod common;

use common::{config, phantom, start, truth};
use rayemb_drr::{Renderer, Siddon};
use rayemb_geom::nalgebra::Vector6;
use rayemb_refine::{DepthSearch, Level, Refiner, Sparse};

#[test]
fn a_run_finished_after_all_its_levels_is_the_whole_refinement() {
    let mu = phantom();
    let truth = truth(&mu, 48);
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    let from = start(&truth, &mu, &Vector6::new(4.0, -3.0, 6.0, 0.02, -0.01, 0.015));
    let levels = vec![Level::new(2, [2, 2, 2], 2.0, 20).unwrap(), Level::new(1, [1, 1, 1], 2.0, 10).unwrap()];
    for (name, c) in [
        ("plain", config(levels.clone())),
        ("depth search", config(levels.clone()).with_depth_search(Some(DepthSearch::default()))),
        ("sparse", config(levels.clone()).with_sparse(Some(Sparse { fraction: 0.5, seed: 3 }))),
    ] {
        let refiner = Refiner::new(&mu, c).unwrap();
        let whole = refiner.refine_masked(&xray, None, &from).unwrap();
        let mut run = refiner.start(&xray, None, &from).unwrap();
        run.run_levels(2).unwrap();
        // The depth search moves the pose and scores it after the levels, in `finish`.
        assert_eq!(run.best_similarity() == whole.similarity, name != "depth search", "{name}");
        let finished = run.finish().unwrap();
        assert_eq!((finished.pose, finished.similarity), (whole.pose, whole.similarity), "{name}");
        assert_eq!(
            (finished.check_similarity, finished.check_drop, finished.iterations),
            (whole.check_similarity, whole.check_drop, whole.iterations),
            "{name}"
        );
        assert_eq!(finished.depth_shift_mm.is_some(), name == "depth search");
        // The check is of the found pose: a real drop, not the initial -inf.
        assert!(whole.check_similarity.is_finite() && whole.check_drop > 0.0, "{name}: {whole:?}");
    }
}

#[test]
fn a_depth_search_at_a_finer_binning_finds_the_depth_the_last_level_leaves() {
    let mu = phantom();
    let truth = truth(&mu, 64);
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    // 3 mm along the viewing axis, and a last level that does not move the pose: what the
    // search finds is its own, on the X-ray at full resolution (the level bins it 4 x 4).
    let from = start(&truth, &mu, &Vector6::new(0.0, 0.0, 3.0, 0.0, 0.0, 0.0));
    let levels = vec![Level::new(4, [1, 1, 1], 1.0, 0).unwrap()];
    let search = DepthSearch { half_range_mm: 5.0, step_mm: 1.0, image_binning: Some(1) };
    let refiner = Refiner::new(&mu, config(levels).with_depth_search(Some(search))).unwrap();
    let found = refiner.refine_masked(&xray, None, &from).unwrap();
    let (_, start_mm) = from.world_to_camera().distance(truth.world_to_camera());
    let (_, err_mm) = found.pose.distance(truth.world_to_camera());
    let shift = found.depth_shift_mm.unwrap();
    assert!(start_mm > 2.9 && err_mm < 0.6, "{start_mm} -> {err_mm} mm (shift {shift})");
    assert!((shift + 3.0).abs() < 0.5, "{shift}");
    // The check stays on the last level's pixels: a real drop at the found pose.
    assert!(found.check_drop > 0.0, "{found:?}");

    // A binning the search's X-ray cannot take fails before any work, as a level's would.
    let bad = DepthSearch { image_binning: Some(0), ..search };
    let levels = vec![Level::new(4, [1, 1, 1], 1.0, 0).unwrap()];
    assert!(Refiner::new(&mu, config(levels).with_depth_search(Some(bad))).is_err());
}
