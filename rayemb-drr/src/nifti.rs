//! Reading NIfTI-1 volumes (`.nii`, `.nii.gz`): CTs as `f32` with `scl_slope`/`scl_inter`
//! applied, label maps as `u16`.
//!
//! The header is parsed by the `nifti` crate; the file is read, decompressed and validated here
//! (dimensions, data type, data length, spacing, affine) so that a truncated or corrupt file is a
//! [`DrrError`], never a panic.

use std::io::Read;
use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Quaternion, UnitQuaternion, Vector3};
use nifti::{Endianness, NiftiHeader, NiftiType};

use crate::error::DrrError;
use crate::volume::{LabelMap, MAX_VOXELS, Volume};

/// The largest NIfTI file read, gzipped or not: [`MAX_VOXELS`] voxels of 8 bytes behind a
/// header and extensions of up to 1 MiB. Checked from the file's size before it is read.
const MAX_NIFTI_FILE_BYTES: u64 = (MAX_VOXELS as u64) * 8 + (1 << 20);

/// Largest decompressed file accepted when its header cannot bound it (8 GiB).
const MAX_DECOMPRESSED: u64 = 8 << 30;

/// Reads a file, gunzipping it when it starts with the gzip magic (whatever its name).
fn read_bytes(path: &Path) -> Result<Vec<u8>, DrrError> {
    let size = std::fs::metadata(path).map_err(|e| DrrError::io(path, e))?.len();
    if size > MAX_NIFTI_FILE_BYTES {
        return Err(DrrError::nifti(format!(
            "{}: the file is {size} bytes, more than the {MAX_NIFTI_FILE_BYTES} of a volume of MAX_VOXELS f64 voxels",
            path.display()
        )));
    }
    let raw = std::fs::read(path).map_err(|e| DrrError::io(path, e))?;
    gunzip_if_needed(raw)
}

fn gunzip_if_needed(raw: Vec<u8>) -> Result<Vec<u8>, DrrError> {
    if raw.len() >= 2 && raw[0] == 0x1f && raw[1] == 0x8b {
        let corrupt = |e: std::io::Error| DrrError::nifti(format!("gzip stream is corrupt or truncated: {e}"));
        let mut decoder = flate2::read::MultiGzDecoder::new(&raw[..]);
        // The header first: it says how many bytes the voxels take, so that a bomb is never
        // decompressed past them.
        let mut out = Vec::with_capacity(352);
        decoder.by_ref().take(352).read_to_end(&mut out).map_err(corrupt)?;
        let limit = match NiftiHeader::from_reader(&out[..out.len().min(348)]) {
            Ok(h) => {
                let ndim = usize::from(h.dim[0]).clamp(1, 3);
                let n = (1..=ndim).map(|a| u128::from(h.dim[a])).product::<u128>();
                check_voxel_count(n)?;
                let elem = u128::try_from(h.bitpix).unwrap_or(8).max(8) / 8;
                let offset = if h.vox_offset.is_finite() && h.vox_offset > 0.0 { h.vox_offset as u128 } else { 352 };
                u64::try_from(offset + n * elem).unwrap_or(MAX_DECOMPRESSED).min(MAX_DECOMPRESSED)
            }
            // `parse` names what is wrong with the header.
            Err(_) => out.len() as u64,
        };
        decoder.take(limit.saturating_sub(out.len() as u64)).read_to_end(&mut out).map_err(corrupt)?;
        Ok(out)
    } else {
        Ok(raw)
    }
}

/// Refuses a volume of more than [`MAX_VOXELS`] voxels.
fn check_voxel_count(n: u128) -> Result<(), DrrError> {
    if n > MAX_VOXELS as u128 {
        return Err(DrrError::nifti(format!(
            "the header claims {n} voxels, more than the {MAX_VOXELS} rayemb reads (MAX_VOXELS)"
        )));
    }
    Ok(())
}

/// A parsed and validated NIfTI file: header facts and the voxel bytes.
struct RawNifti {
    dims: [usize; 3],
    datatype: NiftiType,
    endianness: Endianness,
    slope: f32,
    inter: f32,
    affine: Matrix4<f64>,
    data_offset: usize,
    bytes: Vec<u8>,
}

fn parse(bytes: Vec<u8>) -> Result<RawNifti, DrrError> {
    let bytes = gunzip_if_needed(bytes)?;
    if bytes.len() < 348 {
        return Err(DrrError::nifti(format!("{} bytes is shorter than a NIfTI-1 header (348)", bytes.len())));
    }
    let header = NiftiHeader::from_reader(&bytes[..]).map_err(|e| DrrError::nifti(format!("bad header: {e}")))?;
    if &header.magic != b"n+1\0" {
        return Err(DrrError::nifti(format!(
            "magic {:?} is not a single-file NIfTI-1 (\"n+1\"); .hdr/.img pairs are not supported",
            String::from_utf8_lossy(&header.magic)
        )));
    }
    let ndim = header.dim[0] as usize;
    if !(1..=7).contains(&ndim) {
        return Err(DrrError::nifti(format!("dim[0] = {ndim} is not in 1..=7")));
    }
    let mut dims = [1usize; 3];
    for (a, d) in dims.iter_mut().enumerate().take(ndim.min(3)) {
        *d = header.dim[a + 1] as usize;
    }
    if dims.contains(&0) {
        return Err(DrrError::Empty { what: "NIfTI volume", dims: dims.to_vec() });
    }
    if (4..=ndim).any(|a| header.dim[a] > 1) {
        return Err(DrrError::nifti(format!("only 3D volumes are supported, got dims {:?}", &header.dim[1..=ndim])));
    }
    let datatype = header.data_type().map_err(|e| DrrError::nifti(format!("datatype {}: {e}", header.datatype)))?;
    let elem = match datatype {
        NiftiType::Uint8 | NiftiType::Int8 => 1,
        NiftiType::Int16 | NiftiType::Uint16 => 2,
        NiftiType::Int32 | NiftiType::Uint32 | NiftiType::Float32 => 4,
        NiftiType::Float64 | NiftiType::Int64 | NiftiType::Uint64 => 8,
        other => return Err(DrrError::nifti(format!("unsupported datatype {other:?}"))),
    };
    let n = dims[0] * dims[1] * dims[2];
    check_voxel_count(n as u128)?;
    let vox_offset = header.vox_offset;
    if !vox_offset.is_finite() || vox_offset < 348.0 {
        return Err(DrrError::nifti(format!("vox_offset {vox_offset} is before the end of the header")));
    }
    if vox_offset as f64 > bytes.len() as f64 {
        return Err(DrrError::nifti(format!(
            "truncated: vox_offset {vox_offset} is past the end ({} bytes)",
            bytes.len()
        )));
    }
    let data_offset = vox_offset as usize;
    let needed = (n as u128) * elem as u128 + data_offset as u128;
    if (bytes.len() as u128) < needed {
        return Err(DrrError::nifti(format!(
            "truncated: {} x {} x {} voxels of {elem} bytes from offset {data_offset} need {needed} bytes, file has {}",
            dims[0],
            dims[1],
            dims[2],
            bytes.len()
        )));
    }
    let (slope, inter) = (header.scl_slope, header.scl_inter);
    if !slope.is_finite() || !inter.is_finite() {
        return Err(DrrError::nifti(format!("scl_slope {slope} / scl_inter {inter} are not finite")));
    }
    let affine = affine(&header)?;
    Ok(RawNifti { dims, datatype, endianness: header.endianness, slope, inter, affine, data_offset, bytes })
}

/// The voxel-to-world affine: sform if `sform_code > 0`, else qform if `qform_code > 0`, else
/// the spacing alone (NIfTI's "method 1").
fn affine(h: &NiftiHeader) -> Result<Matrix4<f64>, DrrError> {
    let pixdim = [h.pixdim[1] as f64, h.pixdim[2] as f64, h.pixdim[3] as f64];
    let m = if h.sform_code > 0 {
        let r = |row: &[f32; 4]| [row[0] as f64, row[1] as f64, row[2] as f64, row[3] as f64];
        let (x, y, z) = (r(&h.srow_x), r(&h.srow_y), r(&h.srow_z));
        Matrix4::new(x[0], x[1], x[2], x[3], y[0], y[1], y[2], y[3], z[0], z[1], z[2], z[3], 0.0, 0.0, 0.0, 1.0)
    } else {
        if pixdim.iter().any(|p| !p.is_finite() || *p <= 0.0) {
            return Err(DrrError::BadSpacing { spacing: pixdim });
        }
        if h.qform_code > 0 {
            let (b, c, d) = (h.quatern_b as f64, h.quatern_c as f64, h.quatern_d as f64);
            let a2 = 1.0 - (b * b + c * c + d * d);
            if !a2.is_finite() || a2 < -1e-4 {
                return Err(DrrError::BadAffine { reason: format!("qform quaternion ({b}, {c}, {d}) has norm > 1") });
            }
            let q = UnitQuaternion::from_quaternion(Quaternion::new(a2.max(0.0).sqrt(), b, c, d));
            let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
            let s = Matrix3::from_diagonal(&Vector3::new(pixdim[0], pixdim[1], pixdim[2] * qfac));
            let lin = q.to_rotation_matrix().matrix() * s;
            let mut m = Matrix4::identity();
            m.fixed_view_mut::<3, 3>(0, 0).copy_from(&lin);
            m[(0, 3)] = h.quatern_x as f64;
            m[(1, 3)] = h.quatern_y as f64;
            m[(2, 3)] = h.quatern_z as f64;
            m
        } else {
            Matrix4::new_nonuniform_scaling(&Vector3::new(pixdim[0], pixdim[1], pixdim[2]))
        }
    };
    Ok(m)
}

macro_rules! decode {
    ($bytes:expr, $n:expr, $endian:expr, $t:ty, $out:expr, $conv:expr) => {{
        const W: usize = std::mem::size_of::<$t>();
        let little = matches!($endian, Endianness::Little);
        for (chunk, o) in $bytes.chunks_exact(W).take($n).zip($out.iter_mut()) {
            let mut buf = [0u8; W];
            buf.copy_from_slice(chunk);
            let v = if little { <$t>::from_le_bytes(buf) } else { <$t>::from_be_bytes(buf) };
            *o = $conv(v);
        }
    }};
}

impl RawNifti {
    /// Decodes the voxels as f64 (exact for every supported integer type up to 2^53).
    fn decode_f64(&self) -> Vec<f64> {
        let n = self.dims[0] * self.dims[1] * self.dims[2];
        let b = &self.bytes[self.data_offset..];
        let mut out = vec![0f64; n];
        let e = self.endianness;
        match self.datatype {
            NiftiType::Uint8 => decode!(b, n, e, u8, out, |v: u8| v as f64),
            NiftiType::Int8 => decode!(b, n, e, i8, out, |v: i8| v as f64),
            NiftiType::Int16 => decode!(b, n, e, i16, out, |v: i16| v as f64),
            NiftiType::Uint16 => decode!(b, n, e, u16, out, |v: u16| v as f64),
            NiftiType::Int32 => decode!(b, n, e, i32, out, |v: i32| v as f64),
            NiftiType::Uint32 => decode!(b, n, e, u32, out, |v: u32| v as f64),
            NiftiType::Int64 => decode!(b, n, e, i64, out, |v: i64| v as f64),
            NiftiType::Uint64 => decode!(b, n, e, u64, out, |v: u64| v as f64),
            NiftiType::Float32 => decode!(b, n, e, f32, out, |v: f32| v as f64),
            NiftiType::Float64 => decode!(b, n, e, f64, out, |v: f64| v),
            // `parse` refuses every other type.
            _ => {}
        }
        out
    }
}

impl Volume<f32> {
    /// Reads a NIfTI-1 CT (`.nii` or `.nii.gz`; gzip is detected from the content). Values are
    /// scaled by `scl_slope` / `scl_inter` (when the slope is non-zero, as the standard says), so
    /// a CT stored as int16 with `scl_inter = -1024` reads in Hounsfield units. The affine is the
    /// sform, else the qform, else the spacing alone.
    ///
    /// ```no_run
    /// let ct = rayemb_drr::Volume::from_nifti("data/cxr.nii.gz")?;
    /// assert_eq!(ct.dims(), [512, 512, 133]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn from_nifti(path: impl AsRef<Path>) -> Result<Self, DrrError> {
        let path = path.as_ref();
        Self::from_nifti_bytes_inner(read_bytes(path)?).map_err(|e| match e {
            DrrError::Nifti { reason } => DrrError::Nifti { reason: format!("{}: {reason}", path.display()) },
            other => other,
        })
    }

    /// Reads a NIfTI-1 volume from bytes (plain or gzipped). See [`from_nifti`](Self::from_nifti).
    ///
    /// ```
    /// let err = rayemb_drr::Volume::from_nifti_bytes(&[0u8; 10]).unwrap_err();
    /// assert!(err.to_string().contains("shorter than a NIfTI-1 header"));
    /// ```
    pub fn from_nifti_bytes(bytes: &[u8]) -> Result<Self, DrrError> {
        Self::from_nifti_bytes_inner(bytes.to_vec())
    }

    fn from_nifti_bytes_inner(bytes: Vec<u8>) -> Result<Self, DrrError> {
        let raw = parse(bytes)?;
        let values = raw.decode_f64();
        let (slope, inter) = (raw.slope as f64, raw.inter as f64);
        let scale = slope != 0.0;
        let mut data = Vec::with_capacity(values.len());
        for (index, v) in values.into_iter().enumerate() {
            let x = if scale { v * slope + inter } else { v };
            if !x.is_finite() {
                return Err(DrrError::NonFinite { what: "NIfTI voxel data", index });
            }
            data.push(x as f32);
        }
        Volume::new(raw.dims, data, raw.affine)
    }
}

impl LabelMap {
    /// Reads a NIfTI-1 label map: integer labels in `0..=65535` (any integer or integral float
    /// data type; scaling is ignored, as label maps do not use it).
    ///
    /// ```no_run
    /// let mask = rayemb_drr::LabelMap::from_nifti_labels("data/mask.nii.gz")?;
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn from_nifti_labels(path: impl AsRef<Path>) -> Result<Self, DrrError> {
        let path = path.as_ref();
        Self::labels_from_bytes(read_bytes(path)?)
    }

    /// Reads a NIfTI-1 label map from bytes. See [`LabelMap::from_nifti_labels`].
    ///
    /// ```
    /// assert!(rayemb_drr::LabelMap::from_nifti_labels_bytes(b"garbage").is_err());
    /// ```
    pub fn from_nifti_labels_bytes(bytes: &[u8]) -> Result<Self, DrrError> {
        Self::labels_from_bytes(bytes.to_vec())
    }

    fn labels_from_bytes(bytes: Vec<u8>) -> Result<Self, DrrError> {
        let raw = parse(bytes)?;
        let values = raw.decode_f64();
        let mut data = Vec::with_capacity(values.len());
        for (index, v) in values.into_iter().enumerate() {
            if !(0.0..=65535.0).contains(&v) || v.fract() != 0.0 {
                return Err(DrrError::InvalidParameter {
                    what: "label map",
                    reason: format!("voxel {index} holds {v}, not an integer label in 0..=65535"),
                });
            }
            data.push(v as u16);
        }
        Volume::new(raw.dims, data, raw.affine)
    }
}

/// Encodes a volume as an uncompressed NIfTI-1 (`.nii`) byte buffer, float32, with the affine
/// as sform (code 1 "scanner"). Used to export phantoms and to build test files.
///
/// ```
/// use rayemb_drr::{nifti_bytes, Volume};
/// use rayemb_drr::nalgebra::Matrix4;
/// let v = Volume::filled([3, 2, 2], 1.5f32, Matrix4::new_scaling(2.0))?;
/// let back = Volume::from_nifti_bytes(&nifti_bytes(&v))?;
/// assert_eq!(back, v);
/// # Ok::<(), rayemb_drr::DrrError>(())
/// ```
pub fn nifti_bytes(volume: &Volume<f32>) -> Vec<u8> {
    let mut h = vec![0u8; 352];
    let put_i16 = |h: &mut Vec<u8>, off: usize, v: i16| h[off..off + 2].copy_from_slice(&v.to_le_bytes());
    let put_f32 = |h: &mut Vec<u8>, off: usize, v: f32| h[off..off + 4].copy_from_slice(&v.to_le_bytes());
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    let d = volume.dims();
    put_i16(&mut h, 40, 3);
    for (a, n) in d.iter().enumerate() {
        put_i16(&mut h, 42 + 2 * a, *n as i16);
    }
    for a in 4..8 {
        put_i16(&mut h, 40 + 2 * a, 1);
    }
    put_i16(&mut h, 70, 16); // datatype float32
    put_i16(&mut h, 72, 32); // bitpix
    let sp = volume.spacing();
    put_f32(&mut h, 76, 1.0); // qfac
    for (a, s) in sp.iter().enumerate() {
        put_f32(&mut h, 80 + 4 * a, *s as f32);
    }
    put_f32(&mut h, 108, 352.0); // vox_offset
    put_f32(&mut h, 112, 1.0); // scl_slope
    h[123] = 2; // xyzt_units: mm
    put_i16(&mut h, 254, 1); // sform_code
    let m = volume.voxel_to_world();
    for r in 0..3 {
        for c in 0..4 {
            put_f32(&mut h, 280 + 16 * r + 4 * c, m[(r, c)] as f32);
        }
    }
    h[344..348].copy_from_slice(b"n+1\0");
    h.reserve(volume.len() * 4);
    for v in volume.data() {
        h.extend_from_slice(&v.to_le_bytes());
    }
    h
}
