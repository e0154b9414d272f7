//! [`LevelStep::Newton`]: a last level of Newton steps lands where a last level of ten times as
//! many Adam steps does.

mod common;

use common::{config, phantom, start, truth};
use rayemb_drr::{Renderer, Siddon};
use rayemb_geom::mtre;
use rayemb_geom::nalgebra::{Point3, Vector3, Vector6};
use rayemb_refine::{Level, LevelStep, Refiner};

#[test]
fn six_newton_steps_land_where_sixty_adam_steps_do() {
    let mu = phantom();
    let truth = truth(&mu, 64);
    let xray = Siddon::default().render(&mu, &truth).unwrap();
    let c = mu.center();
    let corners: Vec<Point3<f64>> = [(-1.0, -1.0, -1.0), (1.0, -1.0, 1.0), (-1.0, 1.0, 1.0), (1.0, 1.0, -1.0)]
        .iter()
        .map(|(x, y, z)| c + Vector3::new(*x, *y, *z) * 20.0)
        .collect();
    let coarse = Level::new(2, [2, 2, 2], 2.0, 20).unwrap();
    let fine = Level::new(1, [1, 1, 1], 1.0, 60).unwrap();
    for xi in [Vector6::new(4.0, -3.0, 6.0, 0.02, -0.01, 0.015), Vector6::new(-3.0, 2.0, -8.0, -0.015, 0.02, -0.01)] {
        let from = start(&truth, &mu, &xi);
        let error = |levels: Vec<Level>| {
            let found = Refiner::new(&mu, config(levels)).unwrap().refine(&xray, &from).unwrap();
            mtre(&corners, truth.world_to_camera(), &found.pose).unwrap()
        };
        let before = error(vec![coarse]);
        let adam = error(vec![coarse, fine]);
        let newton = error(vec![coarse, Level { iterations: 6, ..fine }.with_step(LevelStep::Newton)]);
        eprintln!("{before} -> Adam {adam}, Newton {newton} mm");
        // The coarse level leaves millimetres; the Newton level closes them in a tenth of the
        // Adam level's renders, and no worse than it by more than a tenth of a millimetre.
        assert!(before > 2.0 && adam < 1.0, "{before} -> Adam {adam} mm");
        assert!(newton < 0.5 && newton < adam + 0.1, "{before} -> Adam {adam}, Newton {newton} mm");
    }
}
