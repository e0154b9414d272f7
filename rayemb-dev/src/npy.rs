//! Reading NumPy `.npy` arrays (through `npyz`) into flat row-major vectors.

use std::path::Path;

use crate::DevError;

/// A flat array with its shape, in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array<T> {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Values, last dimension fastest.
    pub data: Vec<T>,
}

/// Reads a `.npy` file of f32, f64 or bool (any of which converts to `T` via `npyz`).
pub fn read<T: npyz::Deserialize + Clone>(path: impl AsRef<Path>) -> Result<Array<T>, DevError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let file = npyz::NpyFile::new(&bytes[..]).map_err(|e| format!("{}: {e}", path.display()))?;
    let shape: Vec<usize> = file.shape().iter().map(|d| *d as usize).collect();
    let fortran = matches!(file.order(), npyz::Order::Fortran);
    let data: Vec<T> = file.into_vec().map_err(|e| format!("{}: {e}", path.display()))?;
    if fortran && shape.len() > 1 {
        return Ok(Array { data: fortran_to_c(&data, &shape), shape });
    }
    Ok(Array { shape, data })
}

/// Reorders column-major data (first index fastest) of `shape` to row-major.
fn fortran_to_c<T: Clone>(data: &[T], shape: &[usize]) -> Vec<T> {
    let n = shape.len();
    let mut out = Vec::with_capacity(data.len());
    let mut idx = vec![0usize; n];
    for _ in 0..data.len() {
        // Fortran offset of the current C-order multi-index.
        let mut off = 0;
        let mut stride = 1;
        for a in 0..n {
            off += idx[a] * stride;
            stride *= shape[a];
        }
        out.push(data[off].clone());
        for a in (0..n).rev() {
            idx[a] += 1;
            if idx[a] < shape[a] {
                break;
            }
            idx[a] = 0;
        }
    }
    out
}

/// Reads an `n x 3` array of points.
pub fn read_points3(path: impl AsRef<Path>) -> Result<Vec<[f64; 3]>, DevError> {
    let a: Array<f64> = read_f64(path.as_ref())?;
    if a.shape.len() != 2 || a.shape[1] != 3 {
        return Err(format!("{}: expected n x 3, got {:?}", path.as_ref().display(), a.shape).into());
    }
    Ok(a.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// Reads an `n x 2` array of points.
pub fn read_points2(path: impl AsRef<Path>) -> Result<Vec<[f64; 2]>, DevError> {
    let a: Array<f64> = read_f64(path.as_ref())?;
    if a.shape.len() != 2 || a.shape[1] != 2 {
        return Err(format!("{}: expected n x 2, got {:?}", path.as_ref().display(), a.shape).into());
    }
    Ok(a.data.chunks_exact(2).map(|c| [c[0], c[1]]).collect())
}

/// Reads a float array of either precision as f64.
pub fn read_f64(path: &Path) -> Result<Array<f64>, DevError> {
    match read::<f64>(path) {
        Ok(a) => Ok(a),
        Err(_) => {
            let a: Array<f32> = read(path)?;
            Ok(Array { shape: a.shape, data: a.data.into_iter().map(f64::from).collect() })
        }
    }
}

/// Reads a float array of either precision as f32.
pub fn read_f32(path: &Path) -> Result<Array<f32>, DevError> {
    match read::<f32>(path) {
        Ok(a) => Ok(a),
        Err(_) => {
            let a: Array<f64> = read(path)?;
            Ok(Array { shape: a.shape, data: a.data.into_iter().map(|v| v as f32).collect() })
        }
    }
}
