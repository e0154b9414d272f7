//! `rayemb.Volume` (a CT in HU with its voxel-to-world affine) and `rayemb.Mask` (its bone).

use std::path::PathBuf;

use numpy::{PyArray2, PyArray3, PyReadonlyArray2, PyReadonlyArray3, ToPyArray};
use pyo3::prelude::*;
use rayemb::drr::{BoneSource, Mask, Volume};
use rayemb::geom::nalgebra::Matrix4;

use crate::error;

/// A CT volume in Hounsfield units with its voxel-to-world affine (CT world, mm).
#[pyclass(name = "Volume", module = "rayemb", frozen)]
pub(crate) struct PyVolume {
    pub(crate) inner: Volume<f32>,
}

/// A 4 x 4 float64 array as a matrix.
pub(crate) fn matrix4(a: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Matrix4<f64>> {
    let v = a.as_array();
    if v.shape() != [4, 4] {
        return Err(error(format!("{what} must be 4 x 4, got {:?}", v.shape())));
    }
    Ok(Matrix4::from_fn(|r, c| v[[r, c]]))
}

/// A matrix as a 4 x 4 float64 array.
pub(crate) fn array4<'py>(py: Python<'py>, m: &Matrix4<f64>) -> Bound<'py, PyArray2<f64>> {
    let rows: Vec<Vec<f64>> = (0..4).map(|r| (0..4).map(|c| m[(r, c)]).collect()).collect();
    // Four rows of four: the conversion cannot fail.
    PyArray2::from_vec2(py, &rows).unwrap_or_else(|_| PyArray2::zeros(py, [4, 4], false))
}

#[pymethods]
impl PyVolume {
    /// Reads a NIfTI file (HU).
    #[staticmethod]
    fn from_nifti(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        py.detach(|| Volume::from_nifti(&path)).map(|inner| Self { inner }).map_err(error)
    }

    /// Reads a directory holding one DICOM CT series (HU, the RAS affine a NIfTI conversion gives).
    #[staticmethod]
    fn from_dicom(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        py.detach(|| Volume::from_dicom_series(&path)).map(|inner| Self { inner }).map_err(error)
    }

    /// A volume from an array `hu[i, j, k]` (HU; any float or integer dtype numpy can cast to
    /// float32) and its 4 x 4 voxel-to-world affine (mm), as nibabel's `img.get_fdata()` and
    /// `img.affine` give them.
    #[staticmethod]
    fn from_array(hu: PyReadonlyArray3<'_, f32>, affine: PyReadonlyArray2<'_, f64>) -> PyResult<Self> {
        let a = hu.as_array();
        let (ni, nj, nk) = a.dim();
        let mut data = Vec::with_capacity(ni * nj * nk);
        for k in 0..nk {
            for j in 0..nj {
                for i in 0..ni {
                    data.push(a[[i, j, k]]);
                }
            }
        }
        let inner = Volume::new([ni, nj, nk], data, matrix4(&affine, "affine")?).map_err(error)?;
        inner.check_finite().map_err(error)?;
        Ok(Self { inner })
    }

    /// The voxel counts `(i, j, k)`.
    #[getter]
    fn shape(&self) -> (usize, usize, usize) {
        let [i, j, k] = self.inner.dims();
        (i, j, k)
    }

    /// The 4 x 4 voxel-to-world affine (mm).
    #[getter]
    fn affine<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        array4(py, self.inner.voxel_to_world())
    }

    /// The centre of the voxel grid (CT world, mm).
    #[getter]
    fn center(&self) -> (f64, f64, f64) {
        let c = self.inner.center();
        (c.x, c.y, c.z)
    }

    /// The voxels as a float32 array `[i, j, k]` (HU).
    fn to_array<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray3<f32>> {
        let [ni, nj, nk] = self.inner.dims();
        let a = numpy::ndarray::Array3::from_shape_fn((ni, nj, nk), |(i, j, k)| self.inner.get(i, j, k));
        a.to_pyarray(py)
    }

    /// The same voxels with another voxel-to-world affine (4 x 4, mm).
    fn with_affine(&self, affine: PyReadonlyArray2<'_, f64>) -> PyResult<Self> {
        let inner = self.inner.clone().with_affine(matrix4(&affine, "affine")?).map_err(error)?;
        Ok(Self { inner })
    }

    fn __repr__(&self) -> String {
        let [i, j, k] = self.inner.dims();
        format!("rayemb.Volume({i} x {j} x {k} voxels)")
    }
}

/// A bone mask on a CT's grid.
#[pyclass(name = "Mask", module = "rayemb", frozen)]
pub(crate) struct PyMask {
    pub(crate) inner: Mask,
}

#[pymethods]
impl PyMask {
    /// Reads a NIfTI file on `ct`'s grid: a binary 0/1 mask (every 1 is bone) or a
    /// TotalSegmentator label map (its bone labels), rayemb's rule.
    #[staticmethod]
    fn from_nifti(py: Python<'_>, path: PathBuf, ct: &PyVolume) -> PyResult<Self> {
        py.detach(|| BoneSource::File(path).mask_for(&ct.inner)).map(|inner| Self { inner }).map_err(error)
    }

    /// The voxels of `ct` at or above `threshold_hu`.
    #[staticmethod]
    fn from_hu(ct: &PyVolume, threshold_hu: f32) -> Self {
        Self { inner: Mask::from_hu_threshold(&ct.inner, threshold_hu) }
    }

    /// The number of bone voxels.
    fn count(&self) -> usize {
        self.inner.data().iter().filter(|b| **b).count()
    }

    fn __repr__(&self) -> String {
        let [i, j, k] = self.inner.dims();
        format!("rayemb.Mask({i} x {j} x {k} voxels, {} bone)", self.count())
    }
}
