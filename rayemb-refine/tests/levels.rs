//! [`Refiner::start`]: a refinement run level by level and then finished is the one
//! [`Refiner::refine_masked`] runs, bit for bit, and the score starts compare by before any is
//! finished ([`RefineRun::best_similarity`]) is the one the finished refinement reports, also
//! after a depth search.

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
        assert_eq!(run.best_similarity(), whole.similarity, "{name}");
        let finished = run.finish().unwrap();
        assert_eq!(finished.pose, whole.pose, "{name}");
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
