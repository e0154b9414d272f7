//! `rayemb.Detector`, `rayemb.Registration` and what a registration returns (`rayemb.Result`).

use std::path::PathBuf;

use numpy::{PyArray1, PyArray2, PyReadonlyArray2, PyUntypedArrayMethods, ToPyArray};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyString};
use rayemb::embed::Weights;
use rayemb::geom::Detector;
use rayemb::image::{Circle, FieldOfView, Image, IntensityModel};
use rayemb::prepared::PreparedCt;
use rayemb::{Registration, RegistrationConfig, RegistrationResult, Xray};

use crate::error;
use crate::volume::{PyMask, PyVolume, array4};

/// A C-arm's detector: pixels, their spacing (mm), the source-to-detector distance (mm) and the
/// principal point (px; default the image centre).
#[pyclass(name = "Detector", module = "rayemb", frozen)]
#[derive(Clone, Copy)]
pub(crate) struct PyDetector {
    pub(crate) inner: Detector,
}

#[pymethods]
impl PyDetector {
    /// `pixel_spacing`: one spacing, or `(column, row)` spacings (mm).
    #[new]
    #[pyo3(signature = (height, width, pixel_spacing, sdd, principal_point=None))]
    fn new(
        height: usize,
        width: usize,
        pixel_spacing: &Bound<'_, PyAny>,
        sdd: f64,
        principal_point: Option<(f64, f64)>,
    ) -> PyResult<Self> {
        let [dx, dy] = match pixel_spacing.extract::<f64>() {
            Ok(s) => [s, s],
            Err(_) => {
                let (x, y): (f64, f64) = pixel_spacing.extract()?;
                [x, y]
            }
        };
        let mut inner = Detector::new(height, width, sdd, dx, dy).map_err(error)?;
        if let Some((u, v)) = principal_point {
            inner = inner.with_principal_point(u, v).map_err(error)?;
        }
        Ok(Self { inner })
    }

    /// `(height, width)` in pixels.
    #[getter]
    fn shape(&self) -> (usize, usize) {
        (self.inner.height(), self.inner.width())
    }

    /// The 3 x 3 intrinsic matrix (px).
    #[getter]
    fn intrinsics<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let k = self.inner.intrinsics();
        let rows: Vec<Vec<f64>> = (0..3).map(|r| (0..3).map(|c| k[(r, c)]).collect()).collect();
        PyArray2::from_vec2(py, &rows).unwrap_or_else(|_| PyArray2::zeros(py, [3, 3], false))
    }

    fn __repr__(&self) -> String {
        let d = &self.inner;
        let [dx, dy] = d.pixel_spacing();
        format!("rayemb.Detector({} x {} px, {dx} x {dy} mm, sdd {} mm)", d.height(), d.width(), d.sdd())
    }
}

/// Registration against one CT: prepared once (templates, bone points, refinement volumes),
/// then one pose per X-ray.
#[pyclass(name = "Registration", module = "rayemb", frozen)]
pub(crate) struct PyRegistration {
    inner: Registration,
    /// Kept for `save_prepared` (about the size of its file).
    prepared: PreparedCt,
}

fn load_weights(weights: Option<PathBuf>) -> PyResult<Weights> {
    match weights {
        Some(p) => Weights::load(&p).map_err(|e| error(format!("weights {}: {e}", p.display()))),
        None => Weights::default_patient_wide().map_err(error),
    }
}

/// A config from JSON text or a dict (`RegistrationConfig`'s fields; missing ones are the
/// paper's defaults), or the defaults.
fn config_from(config: Option<&Bound<'_, PyAny>>) -> PyResult<RegistrationConfig> {
    let Some(c) = config else { return Ok(RegistrationConfig::default()) };
    let text: String = if c.is_instance_of::<PyString>() {
        c.extract()?
    } else if c.is_instance_of::<PyDict>() {
        c.py().import("json")?.call_method1("dumps", (c,))?.extract()?
    } else {
        return Err(error("config must be JSON text or a dict"));
    };
    serde_json::from_str(&text).map_err(|e| error(format!("config: {e}")))
}

/// An X-ray array (float32, `[row, column]`) as an image, refusing what cannot be one.
fn image_from(xray: &PyReadonlyArray2<'_, f32>) -> PyResult<Image> {
    let [h, w] = [xray.shape()[0], xray.shape()[1]];
    let data: Vec<f32> = xray.as_array().iter().copied().collect();
    Image::new(h, w, data).map_err(error)
}

/// The field of view of `fov`: `None` found in the pixels, `"full"` the whole image, `(u, v, r)`
/// a circle (px), or an array of the X-ray's size (non-zero inside).
fn xray_with_fov(image: Image, intensity: IntensityModel, fov: Option<&Bound<'_, PyAny>>) -> PyResult<Xray> {
    let (h, w) = (image.height(), image.width());
    let xray = Xray::new(image).with_intensity(intensity);
    let Some(fov) = fov else { return xray.with_detected_fov().map_err(error) };
    if let Ok(s) = fov.extract::<String>() {
        return match s.as_str() {
            "full" => Ok(xray),
            other => Err(error(format!("fov '{other}': None, \"full\", (u, v, r) or a mask array"))),
        };
    }
    if let Ok((u, v, radius)) = fov.extract::<(f64, f64, f64)>() {
        return Ok(xray.with_fov(FieldOfView::full().with_circle(Some(Circle { u, v, radius }))));
    }
    let mask: PyReadonlyArray2<'_, f32> = fov.extract()?;
    if mask.shape() != [h, w] {
        return Err(error(format!("the fov mask is {:?}, the X-ray {h} x {w}", mask.shape())));
    }
    let data = mask.as_array().iter().map(|v| if *v > 0.0 { 1.0 } else { 0.0 }).collect();
    let mask = Image::new(h, w, data).map_err(error)?;
    Ok(xray.with_fov(FieldOfView::full().with_mask(Some(mask))))
}

#[pymethods]
impl PyRegistration {
    /// Prepares registration of X-rays of `detector` to `ct` (HU) with its bone mask:
    /// `weights` a path to encoder weights (default: the embedded patient-wide encoder),
    /// `config` JSON text or a dict of `RegistrationConfig` (default: the paper's settings).
    #[new]
    #[pyo3(signature = (ct, bone, detector, weights=None, config=None))]
    fn new(
        py: Python<'_>,
        ct: &PyVolume,
        bone: &PyMask,
        detector: &PyDetector,
        weights: Option<PathBuf>,
        config: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let weights = load_weights(weights)?;
        let config = config_from(config)?;
        let det = detector.inner;
        py.detach(|| {
            let prepared = PreparedCt::new(&weights, &ct.inner, &bone.inner, &det, &config)?;
            let inner = Registration::from_prepared(weights, prepared.clone(), &det, config)?;
            Ok::<_, rayemb::RayembError>(Self { inner, prepared })
        })
        .map_err(error)
    }

    /// A registration from a prepared CT (`save_prepared`, `rayemb prepare`) for X-rays of
    /// `detector` (any whose working resolution is the one prepared; default: that working
    /// detector itself, for X-rays already at the working size), with the weights it was made
    /// with and its settings.
    #[staticmethod]
    #[pyo3(signature = (path, detector=None, weights=None))]
    fn load_prepared(
        py: Python<'_>,
        path: PathBuf,
        detector: Option<&PyDetector>,
        weights: Option<PathBuf>,
    ) -> PyResult<Self> {
        let weights = load_weights(weights)?;
        let det = detector.map(|d| d.inner);
        py.detach(|| {
            let prepared = PreparedCt::load(&path)?;
            let det = det.unwrap_or(prepared.info().working_detector);
            let config = prepared.info().config.clone();
            let inner = Registration::from_prepared(weights, prepared.clone(), &det, config)?;
            Ok::<_, rayemb::RayembError>(Self { inner, prepared })
        })
        .map_err(error)
    }

    /// Writes the preparation (safetensors; written to a temporary file and renamed).
    fn save_prepared(&self, py: Python<'_>, path: PathBuf) -> PyResult<()> {
        py.detach(|| self.prepared.save(&path)).map_err(error)
    }

    /// Finds the pose of `xray` (float32 `[row, column]`, the detector's size): `intensity`
    /// `"raw"` (detector counts), `"line-integral"` or `"inverted"`; `fov` `None` (found in the
    /// pixels), `"full"`, `(u, v, r)` or a mask array. The GIL is released meanwhile.
    #[pyo3(signature = (xray, intensity="raw", fov=None))]
    fn register(
        &self,
        py: Python<'_>,
        xray: PyReadonlyArray2<'_, f32>,
        intensity: &str,
        fov: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<PyResult_> {
        let model: IntensityModel = intensity.parse().map_err(error)?;
        let xray = xray_with_fov(image_from(&xray)?, model, fov)?;
        let result = py.detach(|| self.inner.register_xray(&xray)).map_err(error)?;
        Ok(PyResult_::new(&self.inner, result))
    }

    /// The bone points landmarks index (n x 3, CT world mm).
    fn points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_array(py, self.inner.points())
    }

    /// The X-rays' detector.
    #[getter]
    fn detector(&self) -> PyDetector {
        PyDetector { inner: *self.inner.detector() }
    }
}

fn points_array<'py>(py: Python<'py>, points: &[rayemb::geom::nalgebra::Point3<f64>]) -> Bound<'py, PyArray2<f64>> {
    let a = numpy::ndarray::Array2::from_shape_fn((points.len(), 3), |(i, c)| points[i][c]);
    a.to_pyarray(py)
}

/// What a registration found.
#[pyclass(name = "Result", module = "rayemb", frozen)]
pub(crate) struct PyResult_ {
    result: RegistrationResult,
    points: Vec<rayemb::geom::nalgebra::Point3<f64>>,
}

impl PyResult_ {
    fn new(reg: &Registration, result: RegistrationResult) -> Self {
        let points = result.landmarks.iter().map(|l| reg.points()[l.point]).collect();
        Self { result, points }
    }
}

#[pymethods]
impl PyResult_ {
    /// The pose: CT world -> camera (4 x 4, mm).
    #[getter]
    fn world_to_camera<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        array4(py, &self.result.pose().to_matrix4())
    }

    /// The PnP pose before refinement (4 x 4).
    #[getter]
    fn pnp_world_to_camera<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        array4(py, &self.result.estimate.pnp.pose.to_matrix4())
    }

    /// The landmarks' pixels in the X-ray as given (n x 2, `(u, v)`: column, row).
    #[getter]
    fn landmarks_2d<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let l = &self.result.landmarks;
        numpy::ndarray::Array2::from_shape_fn((l.len(), 2), |(i, c)| l[i].pixel[c]).to_pyarray(py)
    }

    /// The landmarks' bone points (n x 3, CT world mm).
    #[getter]
    fn landmarks_3d<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        points_array(py, &self.points)
    }

    /// Each landmark's subspace similarity (n).
    #[getter]
    fn similarity<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f32>> {
        let s: Vec<f32> = self.result.landmarks.iter().map(|l| l.similarity).collect();
        s.to_pyarray(py)
    }

    /// Whether each landmark is a PnP inlier (n) of the solve the pose kept started from (the
    /// first solve's when it started from the search over poses).
    #[getter]
    fn inliers<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        let e = &self.result.estimate;
        let pnp = match e.hypothesis {
            rayemb::Hypothesis::Second => e.second_pnp.as_ref().unwrap_or(&e.pnp),
            _ => &e.pnp,
        };
        let v: Vec<bool> = (0..self.result.landmarks.len()).map(|i| pnp.is_inlier(i)).collect();
        v.to_pyarray(py)
    }

    /// The NCC of the X-ray and the CT's DRR at the pose (the agreement check).
    #[getter]
    fn agreement(&self) -> f64 {
        self.result.estimate.agreement
    }

    /// The refinement's check similarity at the pose (`None` without refinement).
    #[getter]
    fn check_similarity(&self) -> Option<f64> {
        self.result.estimate.refinement.as_ref().map(|r| r.check_similarity)
    }

    /// How sharply the check similarity peaks at the pose (`None` without refinement).
    #[getter]
    fn check_drop(&self) -> Option<f64> {
        self.result.estimate.refinement.as_ref().map(|r| r.check_drop)
    }

    /// The tile check at the pose: `(aligned, tiles)`, the tiles of the CT's DRR that line up
    /// with the X-ray and those with edges to judge by (`None` when the check is off).
    #[getter]
    fn alignment(&self) -> Option<(usize, usize)> {
        self.result.estimate.alignment.map(|a| (a.aligned, a.tiles))
    }

    /// What looks wrong with the pose, as messages.
    #[getter]
    fn warnings(&self) -> Vec<String> {
        self.result.warnings.iter().map(ToString::to_string).collect()
    }

    /// Each stage's time (ms): input, landmarks, pnp, refine, check, total.
    #[getter]
    fn timings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let t = &self.result.timings;
        let d = PyDict::new(py);
        for (k, v) in [
            ("input", t.input_ms),
            ("landmarks", t.landmarks_ms),
            ("pnp", t.pnp_ms),
            ("refine", t.refine_ms),
            ("check", t.check_ms),
            ("total", t.total_ms()),
        ] {
            d.set_item(k, v)?;
        }
        Ok(d)
    }

    fn __repr__(&self) -> String {
        format!(
            "rayemb.Result({} landmarks, {} PnP inliers, {} warnings)",
            self.result.landmarks.len(),
            self.result.estimate.pnp.num_inliers,
            self.result.warnings.len()
        )
    }
}
