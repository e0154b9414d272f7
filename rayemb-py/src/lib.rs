//! rayemb for Python: the `rayemb._rayemb` extension module behind the `rayemb` package
//! (`python/rayemb/__init__.py` re-exports it, `__init__.pyi` types it).
//!
//! Arrays cross as numpy arrays: volumes indexed `[i, j, k]` as nibabel gives them (the NIfTI
//! voxel axes), images `[row, column]`, poses as 4 x 4 float64 matrices (CT world -> camera,
//! mm), points in CT world (mm). Registration and rendering release the GIL. Every error is a
//! `rayemb.RayembError` carrying the Rust message.

mod convert;
mod registration;
mod volume;

use pyo3::create_exception;
use pyo3::prelude::*;

create_exception!(_rayemb, RayembError, pyo3::exceptions::PyException, "An error of rayemb, with its message.");

/// `e` as a Python `RayembError`.
pub(crate) fn error(e: impl std::fmt::Display) -> PyErr {
    RayembError::new_err(e.to_string())
}

/// The extension module.
#[pymodule]
fn _rayemb(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("RayembError", m.py().get_type::<RayembError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<volume::PyVolume>()?;
    m.add_class::<volume::PyMask>()?;
    m.add_class::<registration::PyDetector>()?;
    m.add_class::<registration::PyRegistration>()?;
    m.add_class::<registration::PyResult_>()?;
    m.add_function(wrap_pyfunction!(convert::render, m)?)?;
    m.add_function(wrap_pyfunction!(convert::to_diffdrr, m)?)?;
    m.add_function(wrap_pyfunction!(convert::from_diffdrr, m)?)?;
    m.add_function(wrap_pyfunction!(convert::to_diffdrr_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(convert::from_diffdrr_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(convert::phantom, m)?)?;
    Ok(())
}
