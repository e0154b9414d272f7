//! Rigid transforms (SE(3)) in f64: composition, inversion, the se(3) exponential and logarithm,
//! Euler angles and axis-angle.

use nalgebra::{Matrix3, Matrix4, Point3, Rotation3, Vector3, Vector6};
use serde::{Deserialize, Serialize};

use crate::error::{GeomError, finite};

/// A rigid transform `x -> R x + t` with `R` a proper rotation (det +1) and `t` in millimetres.
///
/// It maps points from a *source* frame to a *target* frame; every use in rayemb says which
/// (for example [`Pose`]: CT world to camera).
///
/// ```
/// use rayemb_geom::RigidTransform;
/// use rayemb_geom::nalgebra::{Point3, Vector3};
///
/// let a = RigidTransform::from_axis_angle(Vector3::new(0.0, 0.0, std::f64::consts::FRAC_PI_2),
///                                         Vector3::new(10.0, 0.0, 0.0));
/// let p = a.apply(&Point3::new(1.0, 0.0, 0.0));
/// assert!((p - Point3::new(10.0, 1.0, 0.0)).norm() < 1e-12);
/// assert!((a.inverse().apply(&p) - Point3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RigidTransform {
    rotation: Rotation3<f64>,
    translation: Vector3<f64>,
}

/// The pose of a C-arm view: the rigid transform from **CT world** to **camera** coordinates
/// (camera: origin at the source, x along columns, y along rows, z towards the detector).
///
/// ```
/// use rayemb_geom::{CArmPose, Pose};
/// use rayemb_geom::nalgebra::Point3;
/// let pose: Pose = CArmPose::ap(850.0, Point3::origin()).world_to_camera();
/// // The isocentre sits 850 mm in front of the source, on the principal ray.
/// let iso = pose.apply(&Point3::origin());
/// assert!((iso - Point3::new(0.0, 0.0, 850.0)).norm() < 1e-9);
/// ```
pub type Pose = RigidTransform;

/// A coordinate axis, for Euler-angle conventions.
///
/// ```
/// use rayemb_geom::Axis;
/// assert_eq!(Axis::Z.index(), 2);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Axis {
    /// The first axis.
    X,
    /// The second axis.
    Y,
    /// The third axis.
    Z,
}

impl Axis {
    /// 0, 1 or 2.
    ///
    /// ```
    /// assert_eq!(rayemb_geom::Axis::X.index(), 0);
    /// ```
    pub fn index(self) -> usize {
        match self {
            Axis::X => 0,
            Axis::Y => 1,
            Axis::Z => 2,
        }
    }

    fn unit(self) -> Vector3<f64> {
        let mut v = Vector3::zeros();
        v[self.index()] = 1.0;
        v
    }
}

/// A Tait-Bryan Euler convention `[a, b, c]` (three distinct axes): the rotation is
/// `R = R_a(θ0) · R_b(θ1) · R_c(θ2)`, i.e. intrinsic rotations about `a`, then the new `b`, then
/// the new `c`. This is PyTorch3D's and DiffDRR's `euler_angles_to_matrix` convention.
///
/// ```
/// use rayemb_geom::{Axis, EulerConvention};
/// assert_eq!(EulerConvention::ZXY.axes(), [Axis::Z, Axis::X, Axis::Y]);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum EulerConvention {
    /// `Rx Ry Rz`.
    XYZ,
    /// `Rx Rz Ry`.
    XZY,
    /// `Ry Rx Rz`.
    YXZ,
    /// `Ry Rz Rx`.
    YZX,
    /// `Rz Rx Ry`: DiffDRR's and the paper's C-arm convention.
    ZXY,
    /// `Rz Ry Rx`: yaw, pitch, roll.
    ZYX,
}

impl EulerConvention {
    /// The three axes in multiplication order.
    ///
    /// ```
    /// use rayemb_geom::{Axis, EulerConvention};
    /// assert_eq!(EulerConvention::ZYX.axes(), [Axis::Z, Axis::Y, Axis::X]);
    /// ```
    pub fn axes(self) -> [Axis; 3] {
        use Axis::*;
        match self {
            EulerConvention::XYZ => [X, Y, Z],
            EulerConvention::XZY => [X, Z, Y],
            EulerConvention::YXZ => [Y, X, Z],
            EulerConvention::YZX => [Y, Z, X],
            EulerConvention::ZXY => [Z, X, Y],
            EulerConvention::ZYX => [Z, Y, X],
        }
    }

    /// The rotation matrix of the angles `[θ0, θ1, θ2]` (radians).
    ///
    /// ```
    /// use rayemb_geom::EulerConvention;
    /// let r = EulerConvention::ZXY.to_rotation([0.3, -0.2, 0.1]);
    /// let back = EulerConvention::ZXY.from_rotation(&r);
    /// assert!((back[0] - 0.3).abs() < 1e-12 && (back[1] + 0.2).abs() < 1e-12);
    /// ```
    pub fn to_rotation(self, angles: [f64; 3]) -> Rotation3<f64> {
        let [a, b, c] = self.axes();
        Rotation3::from_axis_angle(&nalgebra::Unit::new_unchecked(a.unit()), angles[0])
            * Rotation3::from_axis_angle(&nalgebra::Unit::new_unchecked(b.unit()), angles[1])
            * Rotation3::from_axis_angle(&nalgebra::Unit::new_unchecked(c.unit()), angles[2])
    }

    /// The angles `[θ0, θ1, θ2]` of a rotation, with `θ1` in `[-π/2, π/2]` and the others in
    /// `(-π, π]`. At gimbal lock (`|θ1| = π/2`) the split between `θ0` and `θ2` is arbitrary.
    ///
    /// ```
    /// use rayemb_geom::EulerConvention;
    /// let r = EulerConvention::ZYX.to_rotation([1.0, 0.5, -2.0]);
    /// let a = EulerConvention::ZYX.from_rotation(&r);
    /// assert!((EulerConvention::ZYX.to_rotation(a).matrix() - r.matrix()).norm() < 1e-12);
    /// ```
    pub fn from_rotation(self, rotation: &Rotation3<f64>) -> [f64; 3] {
        let [a, b, c] = self.axes();
        let (i, j, k) = (a.index(), b.index(), c.index());
        // +1 for the cyclic orders (xyz, yzx, zxy), -1 otherwise.
        let s = if (j + 3 - i) % 3 == 1 { 1.0 } else { -1.0 };
        let m = rotation.matrix();
        let theta1 = (s * m[(i, k)]).clamp(-1.0, 1.0).asin();
        let theta0 = (-s * m[(j, k)]).atan2(m[(k, k)]);
        let theta2 = (-s * m[(i, j)]).atan2(m[(i, i)]);
        [theta0, theta1, theta2]
    }
}

impl Default for RigidTransform {
    fn default() -> Self {
        Self::identity()
    }
}

impl RigidTransform {
    /// The identity.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::Point3;
    /// let p = Point3::new(1.0, 2.0, 3.0);
    /// assert_eq!(RigidTransform::identity().apply(&p), p);
    /// ```
    pub fn identity() -> Self {
        Self { rotation: Rotation3::identity(), translation: Vector3::zeros() }
    }

    /// From a rotation and a translation (mm).
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::{Rotation3, Vector3};
    /// let t = RigidTransform::new(Rotation3::identity(), Vector3::new(0.0, 0.0, 5.0));
    /// assert_eq!(t.translation().z, 5.0);
    /// ```
    pub fn new(rotation: Rotation3<f64>, translation: Vector3<f64>) -> Self {
        Self { rotation, translation }
    }

    /// From a 3x3 matrix that must be a proper rotation (orthonormal within 1e-6, det +1) and a
    /// translation. A reflection (det -1) is refused: see [`GeomError::NotARotation`].
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::{Matrix3, Vector3};
    /// let mirror = Matrix3::from_diagonal(&Vector3::new(-1.0, 1.0, 1.0));
    /// assert!(RigidTransform::from_matrix3(&mirror, Vector3::zeros()).is_err());
    /// ```
    pub fn from_matrix3(rotation: &Matrix3<f64>, translation: Vector3<f64>) -> Result<Self, GeomError> {
        for v in rotation.iter().chain(translation.iter()) {
            finite("rigid transform entry", *v)?;
        }
        let det = rotation.determinant();
        let orthogonality_error = (rotation.transpose() * rotation - Matrix3::identity()).abs().max();
        if orthogonality_error > 1e-6 || det <= 0.0 {
            return Err(GeomError::NotARotation { det, orthogonality_error });
        }
        // Re-orthonormalise so that composing many transforms does not drift.
        let rotation = Rotation3::from_matrix_eps(rotation, 1e-15, 100, Rotation3::identity());
        Ok(Self { rotation, translation })
    }

    /// From a homogeneous 4x4 matrix `[R t; 0 0 0 1]`, validated as in
    /// [`from_matrix3`](Self::from_matrix3).
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::Matrix4;
    /// let t = RigidTransform::from_matrix4(&Matrix4::identity())?;
    /// assert_eq!(t.to_matrix4(), Matrix4::identity());
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn from_matrix4(m: &Matrix4<f64>) -> Result<Self, GeomError> {
        let row = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if row[0].abs() > 1e-9 || row[1].abs() > 1e-9 || row[2].abs() > 1e-9 || (row[3] - 1.0).abs() > 1e-9 {
            return Err(GeomError::NotRigid { row });
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let t: Vector3<f64> = m.fixed_view::<3, 1>(0, 3).into_owned();
        Self::from_matrix3(&r, t)
    }

    /// From nested rows, as JSON files store 4x4 matrices.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// let rows = [[1.0, 0.0, 0.0, 1.0], [0.0, 1.0, 0.0, 2.0], [0.0, 0.0, 1.0, 3.0], [0.0, 0.0, 0.0, 1.0]];
    /// assert_eq!(RigidTransform::from_rows(&rows)?.translation().y, 2.0);
    /// # Ok::<(), rayemb_geom::GeomError>(())
    /// ```
    pub fn from_rows(rows: &[[f64; 4]; 4]) -> Result<Self, GeomError> {
        let m = Matrix4::from_fn(|r, c| rows[r][c]);
        Self::from_matrix4(&m)
    }

    /// The homogeneous 4x4 matrix.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// assert_eq!(RigidTransform::identity().to_matrix4()[(3, 3)], 1.0);
    /// ```
    pub fn to_matrix4(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(self.rotation.matrix());
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }

    /// From a rotation vector (axis times angle, radians) and a translation (mm).
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::Vector3;
    /// let t = RigidTransform::from_axis_angle(Vector3::new(0.1, 0.2, 0.3), Vector3::zeros());
    /// assert!((t.axis_angle() - Vector3::new(0.1, 0.2, 0.3)).norm() < 1e-12);
    /// ```
    pub fn from_axis_angle(axis_angle: Vector3<f64>, translation: Vector3<f64>) -> Self {
        Self { rotation: Rotation3::new(axis_angle), translation }
    }

    /// From Euler angles (radians) in `convention` and a translation (mm).
    ///
    /// ```
    /// use rayemb_geom::{EulerConvention, RigidTransform};
    /// use rayemb_geom::nalgebra::Vector3;
    /// let t = RigidTransform::from_euler(EulerConvention::ZXY, [0.1, 0.2, 0.3], Vector3::zeros());
    /// let a = t.euler(EulerConvention::ZXY);
    /// assert!((a[2] - 0.3).abs() < 1e-12);
    /// ```
    pub fn from_euler(convention: EulerConvention, angles: [f64; 3], translation: Vector3<f64>) -> Self {
        Self { rotation: convention.to_rotation(angles), translation }
    }

    /// The rotation.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// assert_eq!(RigidTransform::identity().rotation().angle(), 0.0);
    /// ```
    pub fn rotation(&self) -> &Rotation3<f64> {
        &self.rotation
    }

    /// The translation (mm).
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// assert_eq!(RigidTransform::identity().translation().norm(), 0.0);
    /// ```
    pub fn translation(&self) -> &Vector3<f64> {
        &self.translation
    }

    /// The rotation vector (axis times angle in `[0, π]`).
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// assert_eq!(RigidTransform::identity().axis_angle().norm(), 0.0);
    /// ```
    pub fn axis_angle(&self) -> Vector3<f64> {
        self.rotation.scaled_axis()
    }

    /// Euler angles of the rotation in `convention` (see [`EulerConvention::from_rotation`]).
    ///
    /// ```
    /// use rayemb_geom::{EulerConvention, RigidTransform};
    /// assert_eq!(RigidTransform::identity().euler(EulerConvention::ZYX), [0.0, 0.0, 0.0]);
    /// ```
    pub fn euler(&self, convention: EulerConvention) -> [f64; 3] {
        convention.from_rotation(&self.rotation)
    }

    /// Applies the transform to a point.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::{Point3, Vector3};
    /// let t = RigidTransform::from_axis_angle(Vector3::zeros(), Vector3::new(1.0, 0.0, 0.0));
    /// assert_eq!(t.apply(&Point3::origin()), Point3::new(1.0, 0.0, 0.0));
    /// ```
    #[inline]
    pub fn apply(&self, p: &Point3<f64>) -> Point3<f64> {
        self.rotation * p + self.translation
    }

    /// Applies the rotation only (for directions).
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::Vector3;
    /// let t = RigidTransform::from_axis_angle(Vector3::zeros(), Vector3::new(1.0, 0.0, 0.0));
    /// assert_eq!(t.apply_vector(&Vector3::x()), Vector3::x());
    /// ```
    #[inline]
    pub fn apply_vector(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * v
    }

    /// The inverse transform.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::Vector3;
    /// let t = RigidTransform::from_axis_angle(Vector3::new(0.3, 0.0, 0.0), Vector3::new(1.0, 2.0, 3.0));
    /// let id = t.then(&t.inverse());
    /// assert!(id.translation().norm() < 1e-12 && id.rotation().angle() < 1e-12);
    /// ```
    pub fn inverse(&self) -> Self {
        let rinv = self.rotation.inverse();
        Self { rotation: rinv, translation: -(rinv * self.translation) }
    }

    /// `self` followed by `next`: the transform `x -> next(self(x))`.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::{Point3, Vector3};
    /// let a = RigidTransform::from_axis_angle(Vector3::new(0.0, 0.0, 1.0), Vector3::zeros());
    /// let b = RigidTransform::from_axis_angle(Vector3::zeros(), Vector3::new(5.0, 0.0, 0.0));
    /// let p = Point3::new(1.0, 2.0, 3.0);
    /// assert!((a.then(&b).apply(&p) - b.apply(&a.apply(&p))).norm() < 1e-12);
    /// ```
    pub fn then(&self, next: &RigidTransform) -> Self {
        Self {
            rotation: next.rotation * self.rotation,
            translation: next.rotation * self.translation + next.translation,
        }
    }

    /// The se(3) exponential of `xi = [ρ; φ]`: `ρ` (mm) is the translational part and `φ`
    /// (radians) the rotation vector; `exp` gives `R = exp([φ]×)` and `t = V(φ) ρ`.
    /// This is the ordering of PyTorch3D's `se3_exp_map` (used by DiffDRR).
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::Vector6;
    /// let xi = Vector6::new(1.0, -2.0, 3.0, 0.1, 0.2, -0.3);
    /// assert!((RigidTransform::exp(&xi).log() - xi).norm() < 1e-12);
    /// ```
    pub fn exp(xi: &Vector6<f64>) -> Self {
        let rho = Vector3::new(xi[0], xi[1], xi[2]);
        let phi = Vector3::new(xi[3], xi[4], xi[5]);
        let rotation = Rotation3::new(phi);
        Self { rotation, translation: left_jacobian(&phi) * rho }
    }

    /// The se(3) logarithm `[ρ; φ]`, the inverse of [`exp`](Self::exp) for rotation angles below π.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// assert_eq!(RigidTransform::identity().log().norm(), 0.0);
    /// ```
    pub fn log(&self) -> Vector6<f64> {
        let phi = self.rotation.scaled_axis();
        let rho = inverse_left_jacobian(&phi) * self.translation;
        Vector6::new(rho[0], rho[1], rho[2], phi[0], phi[1], phi[2])
    }

    /// The angle of the relative rotation `self⁻¹ · other` (radians) and the distance between
    /// the translations (mm): the usual rotation and translation errors between two poses.
    ///
    /// ```
    /// use rayemb_geom::RigidTransform;
    /// use rayemb_geom::nalgebra::Vector3;
    /// let a = RigidTransform::identity();
    /// let b = RigidTransform::from_axis_angle(Vector3::new(0.0, 0.1, 0.0), Vector3::new(3.0, 4.0, 0.0));
    /// let (rot, trans) = a.distance(&b);
    /// assert!((rot - 0.1).abs() < 1e-12 && (trans - 5.0).abs() < 1e-12);
    /// ```
    pub fn distance(&self, other: &RigidTransform) -> (f64, f64) {
        let rel = self.rotation.inverse() * other.rotation;
        // Through the quaternion: acos of (trace - 1) / 2 loses all precision near 0 and turns
        // NaN when rounding pushes its argument past 1.
        let angle = nalgebra::UnitQuaternion::from_rotation_matrix(&rel).angle();
        (angle, (self.translation - other.translation).norm())
    }
}

fn hat(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// `V(φ) = I + (1 - cos θ)/θ² [φ]× + (θ - sin θ)/θ³ [φ]×²`.
fn left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = hat(phi);
    let (a, b) = if theta2 < 1e-8 {
        // Taylor series: the closed forms lose all precision here.
        (0.5 - theta2 / 24.0, 1.0 / 6.0 - theta2 / 120.0)
    } else {
        let theta = theta2.sqrt();
        ((1.0 - theta.cos()) / theta2, (theta - theta.sin()) / (theta2 * theta))
    };
    Matrix3::identity() + k * a + k * k * b
}

/// `V(φ)⁻¹ = I - ½ [φ]× + (1/θ²)(1 - θ sin θ / (2 (1 - cos θ))) [φ]×²`.
fn inverse_left_jacobian(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = hat(phi);
    let c = if theta2 < 1e-8 {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        let theta = theta2.sqrt();
        (1.0 - theta * theta.sin() / (2.0 * (1.0 - theta.cos()))) / theta2
    };
    Matrix3::identity() - k * 0.5 + k * k * c
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn conventions() -> impl Strategy<Value = EulerConvention> {
        prop_oneof![
            Just(EulerConvention::XYZ),
            Just(EulerConvention::XZY),
            Just(EulerConvention::YXZ),
            Just(EulerConvention::YZX),
            Just(EulerConvention::ZXY),
            Just(EulerConvention::ZYX),
        ]
    }

    fn vec3(r: f64) -> impl Strategy<Value = Vector3<f64>> {
        (-r..r, -r..r, -r..r).prop_map(|(a, b, c)| Vector3::new(a, b, c))
    }

    #[test]
    fn euler_matches_elementary_rotations() {
        // ZXY at (a, b, c) = Rz(a) Rx(b) Ry(c), written out by hand.
        let (a, b, c) = (0.3_f64, -0.4_f64, 0.7_f64);
        let rz = Matrix3::new(a.cos(), -a.sin(), 0.0, a.sin(), a.cos(), 0.0, 0.0, 0.0, 1.0);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, b.cos(), -b.sin(), 0.0, b.sin(), b.cos());
        let ry = Matrix3::new(c.cos(), 0.0, c.sin(), 0.0, 1.0, 0.0, -c.sin(), 0.0, c.cos());
        let r = EulerConvention::ZXY.to_rotation([a, b, c]);
        assert!((r.matrix() - rz * rx * ry).norm() < 1e-14);
    }

    #[test]
    fn reflections_are_refused() {
        let m = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0); // swaps y and z
        assert!(matches!(RigidTransform::from_matrix3(&m, Vector3::zeros()), Err(GeomError::NotARotation { .. })));
        let scaled = Matrix3::identity() * 1.01;
        assert!(RigidTransform::from_matrix3(&scaled, Vector3::zeros()).is_err());
        let nan = Matrix3::new(f64::NAN, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        assert!(matches!(RigidTransform::from_matrix3(&nan, Vector3::zeros()), Err(GeomError::NonFinite { .. })));
    }

    #[test]
    fn distance_of_nearly_equal_rotations_is_finite_and_small() {
        let a = RigidTransform::from_axis_angle(Vector3::new(0.3, -0.2, 0.1), Vector3::zeros());
        let b = RigidTransform::from_axis_angle(Vector3::new(0.3, -0.2, 0.1 + 1e-9), Vector3::zeros());
        let (rot, _) = a.distance(&b);
        assert!(rot.is_finite() && rot < 1e-8, "{rot}");
        assert_eq!(a.distance(&a).0, 0.0);
    }

    #[test]
    fn log_near_pi_is_finite() {
        let t = RigidTransform::from_axis_angle(
            Vector3::new(0.0, 0.0, std::f64::consts::PI - 1e-9),
            Vector3::new(1.0, 2.0, 3.0),
        );
        let xi = t.log();
        assert!(xi.iter().all(|v| v.is_finite()));
        let back = RigidTransform::exp(&xi);
        assert!((back.translation() - t.translation()).norm() < 1e-6);
    }

    proptest! {
        #[test]
        fn euler_round_trip(conv in conventions(), a in -3.1..3.1f64, b in -1.5..1.5f64, c in -3.1..3.1f64) {
            let r = conv.to_rotation([a, b, c]);
            let back = conv.from_rotation(&r);
            prop_assert!((back[0] - a).abs() < 1e-9 && (back[1] - b).abs() < 1e-9 && (back[2] - c).abs() < 1e-9,
                "{:?}: {:?} vs {:?}", conv, back, [a, b, c]);
        }

        #[test]
        fn exp_log_round_trip(rho in vec3(500.0), phi in vec3(1.7)) {
            let xi = Vector6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z);
            let back = RigidTransform::exp(&xi).log();
            prop_assert!((back - xi).norm() < 1e-8 * (1.0 + xi.norm()));
        }

        #[test]
        fn exp_of_small_steps_matches_first_order(rho in vec3(1.0), phi in vec3(1e-5)) {
            let xi = Vector6::new(rho.x, rho.y, rho.z, phi.x, phi.y, phi.z);
            let t = RigidTransform::exp(&xi);
            // For tiny rotations t ≈ ρ.
            prop_assert!((t.translation() - rho).norm() < 1e-4);
        }

        #[test]
        fn inverse_and_composition(aa in vec3(3.0), t in vec3(300.0), bb in vec3(3.0), u in vec3(300.0), p in vec3(200.0)) {
            let a = RigidTransform::from_axis_angle(aa, t);
            let b = RigidTransform::from_axis_angle(bb, u);
            let p = Point3::from(p);
            prop_assert!((a.inverse().apply(&a.apply(&p)) - p).norm() < 1e-9);
            prop_assert!((a.then(&b).apply(&p) - b.apply(&a.apply(&p))).norm() < 1e-9);
            let m = a.to_matrix4();
            let back = RigidTransform::from_matrix4(&m).unwrap();
            prop_assert!((back.apply(&p) - a.apply(&p)).norm() < 1e-9);
        }

        #[test]
        fn axis_angle_round_trip(aa in vec3(1.8)) {
            prop_assume!(aa.norm() < std::f64::consts::PI - 1e-3);
            let t = RigidTransform::from_axis_angle(aa, Vector3::zeros());
            prop_assert!((t.axis_angle() - aa).norm() < 1e-9);
        }
    }
}
