//! The eval-dev benchmark format, which the library reads ([`rayemb::benchmark`]), under the
//! names the examples and tests use; and the perturbed starting poses of the refinement
//! benchmark.

use nalgebra::Point3;
use rayemb::geom::RigidTransform;

pub use rayemb::benchmark::{
    Benchmark as EvalDev, BenchmarkCase as EvalCase, BenchmarkLandmark as Landmark, CaseJson, RenderInfo, load_case,
};

/// `truth` (CT world -> camera) moved by a rotation of exactly `rotation_rad` about a uniformly
/// random axis through `center` (CT world, mm) and a translation of exactly `translation_mm` in a
/// uniformly random direction (CT world), both drawn from `seed`: the starting poses of the
/// refinement benchmark (5 deg and 15 mm there).
pub fn perturbed_pose(
    truth: &rayemb::geom::Pose,
    center: &Point3<f64>,
    rotation_rad: f64,
    translation_mm: f64,
    seed: u64,
) -> rayemb::geom::Pose {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut unit = || -> nalgebra::Vector3<f64> {
        loop {
            // Rejection sampling in the unit ball gives a uniform direction.
            let v = nalgebra::Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let n = v.norm();
            if n > 1e-3 && n <= 1.0 {
                return v / n;
            }
        }
    };
    let axis = unit();
    let dir = unit();
    let rot = nalgebra::Rotation3::new(axis * rotation_rad);
    // X -> center + R (X - center) + t, then the true pose.
    let moved = RigidTransform::new(rot, center.coords - rot * center.coords + dir * translation_mm);
    moved.then(truth)
}
