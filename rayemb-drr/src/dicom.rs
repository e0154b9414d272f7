//! Reading a CT from a directory of DICOM slices (one file per slice, uncompressed).
//!
//! The files are parsed by dicom-rs (`dicom-object`, `dicom-pixeldata` without codecs); the
//! checks that turn a pile of slices into one volume are here: one series, one grid, slices
//! evenly spaced along the slice normal, no duplicates. Every failure is a [`DrrError`] that
//! names the file.
//!
//! Frames: DICOM positions are in the patient frame LPS+ (+x to the patient's left, +y
//! posterior, +z superior). The volume's CT world is RAS+, as a NIfTI conversion of the same
//! slices and [`Volume::from_nifti`] give it: `RAS = diag(-1, -1, 1) · LPS`.

use std::collections::BTreeSet;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

use dicom_dictionary_std::uids;
use dicom_object::FileMetaTable;
use dicom_pixeldata::PixelDecoder;
use nalgebra::{Matrix4, Vector3};
use rayemb_image::dicom::{DicomFile, attr, check_transfer_syntax, error_chain};
use rayon::prelude::*;

use crate::error::DrrError;
use crate::volume::{MAX_VOXELS, Volume};

/// Gaps along the normal may differ from the series' median gap by this fraction of it...
const GAP_REL_TOL: f64 = 0.01;
/// ...or by this many millimetres, whichever is larger (DS values carry rounding).
const GAP_ABS_TOL_MM: f64 = 0.01;
/// Tolerance on direction cosines: equal between slices, unit length, orthogonal.
const COSINE_TOL: f64 = 1e-4;
/// Direction cosines written with few digits are still accepted as unit and orthogonal.
const UNIT_TOL: f64 = 1e-3;
/// Relative tolerance on pixel spacings between slices.
const SPACING_REL_TOL: f64 = 1e-4;

/// The facts of one slice needed to place it, read without its pixel data.
#[derive(Debug, Clone)]
struct SliceHeader {
    path: PathBuf,
    series_uid: String,
    rows: u32,
    columns: u32,
    /// `[between rows, between columns]` (mm), DICOM's order.
    pixel_spacing: [f64; 2],
    /// Row direction (along a row: increasing column index), then column direction, unit (LPS).
    orientation: [Vector3<f64>; 2],
    /// Centre of the first transmitted pixel (mm, LPS).
    position: Vector3<f64>,
    /// SliceThickness, else SpacingBetweenSlices (mm), when present and usable.
    thickness: Option<f64>,
}

/// The largest CT slice file read (bytes): a 4096 x 4096 slice of 16-bit samples is 32 MiB.
const MAX_SLICE_BYTES: u64 = 256 << 20;

fn dicom_err(path: &Path, reason: impl Into<String>) -> DrrError {
    DrrError::Dicom { path: path.to_path_buf(), reason: reason.into() }
}

fn has_dcm_extension(path: &Path) -> bool {
    path.extension().is_some_and(|e| e.eq_ignore_ascii_case("dcm"))
}

/// Reads the file meta and the header of one file. `Ok(None)`: not a DICOM image file (no
/// `DICM` magic and no `.dcm` name, or a DICOMDIR).
fn read_header(path: &Path) -> Result<Option<SliceHeader>, DrrError> {
    let mut file = File::open(path).map_err(|e| DrrError::io(path, e))?;
    let mut head = [0u8; 132];
    let mut got = 0;
    while got < head.len() {
        match file.read(&mut head[got..]) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(DrrError::io(path, e)),
        }
    }
    if got < head.len() || &head[128..132] != b"DICM" {
        if has_dcm_extension(path) {
            return Err(dicom_err(path, "no \"DICM\" magic at byte 128 (truncated, or not a DICOM Part 10 file)"));
        }
        return Ok(None);
    }
    drop(file);
    // The whole file through the length guard (the meta group's parser, too, allocates what a
    // length field claims), then the meta group alone: DICOMDIRs and compressed slices are
    // told apart before the data set is parsed.
    let bytes = DicomFile::read_checked(path, MAX_SLICE_BYTES)?;
    let meta = FileMetaTable::from_reader(&bytes[128..])
        .map_err(|e| dicom_err(path, format!("file meta group: {}", error_chain(&e))))?;
    if meta.media_storage_sop_class_uid() == uids::MEDIA_STORAGE_DIRECTORY_STORAGE {
        return Ok(None);
    }
    check_transfer_syntax(meta.transfer_syntax(), path)?;
    // Pixel data included: dicom-rs ends a data set quietly at the end of the file, so a file
    // cut between two elements reads as a shorter one, and only the presence of PixelData (the
    // last element of an image) shows that it is complete.
    let f = DicomFile::from_bytes(&bytes, path)?;
    if f.get(attr::PIXEL_DATA).is_none() {
        return Err(f.missing(attr::PIXEL_DATA).into());
    }
    header_of(&f).map(Some)
}

fn header_of(f: &DicomFile) -> Result<SliceHeader, DrrError> {
    let series_uid = f.required_text(attr::SERIES_INSTANCE_UID)?;
    if f.uint(attr::NUMBER_OF_FRAMES)?.is_some_and(|n| n > 1) {
        let reason = "multi-frame (enhanced) images are not supported; one slice per file";
        return Err(f.invalid(attr::NUMBER_OF_FRAMES, reason).into());
    }
    if f.uint(attr::SAMPLES_PER_PIXEL)?.is_some_and(|n| n != 1) {
        return Err(f.invalid(attr::SAMPLES_PER_PIXEL, "a CT slice has one sample per pixel").into());
    }
    let positive_dim = |a| match f.uint(a)? {
        None => Err(f.missing(a)),
        Some(0) => Err(f.invalid(a, "must be > 0")),
        Some(n) => Ok(n),
    };
    let rows = positive_dim(attr::ROWS)?;
    let columns = positive_dim(attr::COLUMNS)?;
    // Before the volume is allocated from what the headers claim: each slice's pixels must be
    // in its file, so the allocation is bounded by the bytes of the series.
    f.check_pixel_count(rows, columns)?;
    let bits_allocated = f.required_u16(attr::BITS_ALLOCATED)?;
    if let Some(pixel_data) = f.get(attr::PIXEL_DATA) {
        f.check_pixel_data_holds(pixel_data, rows, columns, bits_allocated)?;
    }
    let pixel_spacing = f.floats_n::<2>(attr::PIXEL_SPACING)?;
    if pixel_spacing.iter().any(|s| *s <= 0.0) {
        return Err(f.invalid(attr::PIXEL_SPACING, "spacings must be > 0").into());
    }
    let iop = f.floats_n::<6>(attr::IMAGE_ORIENTATION_PATIENT)?;
    let row_dir = Vector3::new(iop[0], iop[1], iop[2]);
    let col_dir = Vector3::new(iop[3], iop[4], iop[5]);
    let (nr, nc) = (row_dir.norm(), col_dir.norm());
    let dot = row_dir.dot(&col_dir) / (nr * nc);
    if (nr - 1.0).abs() > UNIT_TOL || (nc - 1.0).abs() > UNIT_TOL || !dot.is_finite() || dot.abs() > UNIT_TOL {
        let reason = format!("direction cosines must be unit and orthogonal (norms {nr:.6}, {nc:.6}, cosine {dot:.6})");
        return Err(f.invalid(attr::IMAGE_ORIENTATION_PATIENT, reason).into());
    }
    let ipp = f.floats_n::<3>(attr::IMAGE_POSITION_PATIENT)?;
    let thickness = [attr::SLICE_THICKNESS, attr::SPACING_BETWEEN_SLICES]
        .into_iter()
        .find_map(|a| f.floats(a).ok().flatten().and_then(|v| v.first().copied()).filter(|t| *t > 0.0));
    Ok(SliceHeader {
        path: f.path().to_path_buf(),
        series_uid,
        rows,
        columns,
        pixel_spacing,
        orientation: [row_dir / nr, col_dir / nc],
        position: Vector3::new(ipp[0], ipp[1], ipp[2]),
        thickness,
    })
}

/// The headers of every DICOM image file directly in `dir`, in file-name order.
fn scan(dir: &Path) -> Result<Vec<SliceHeader>, DrrError> {
    let entries = std::fs::read_dir(dir).map_err(|e| DrrError::io(dir, e))?;
    let mut paths = Vec::new();
    for entry in entries {
        let path = entry.map_err(|e| DrrError::io(dir, e))?.path();
        if path.is_file() {
            paths.push(path);
        }
    }
    paths.sort();
    // Collected in order first so that the error reported is the first file's, whatever the
    // thread timing.
    let headers: Vec<Result<Option<SliceHeader>, DrrError>> = paths.par_iter().map(|p| read_header(p)).collect();
    let mut out = Vec::with_capacity(headers.len());
    for h in headers {
        if let Some(h) = h? {
            out.push(h);
        }
    }
    Ok(out)
}

fn fmt3(v: &Vector3<f64>) -> String {
    format!("[{}, {}, {}]", v[0], v[1], v[2])
}

fn check_same_grid(reference: &SliceHeader, s: &SliceHeader) -> Result<(), DrrError> {
    let differ = |what: &'static str, expected: String, got: String| DrrError::InconsistentSlices {
        file: s.path.clone(),
        reference: Box::new(reference.path.clone()),
        what,
        expected,
        got,
    };
    if (s.rows, s.columns) != (reference.rows, reference.columns) {
        return Err(differ(
            "Rows x Columns",
            format!("{} x {}", reference.rows, reference.columns),
            format!("{} x {}", s.rows, s.columns),
        ));
    }
    let spacing_differs = s
        .pixel_spacing
        .iter()
        .zip(&reference.pixel_spacing)
        .any(|(a, b)| (a - b).abs() > SPACING_REL_TOL * b.abs().max(1.0));
    if spacing_differs {
        return Err(differ("PixelSpacing", format!("{:?}", reference.pixel_spacing), format!("{:?}", s.pixel_spacing)));
    }
    let cosines_differ = s.orientation.iter().zip(&reference.orientation).any(|(a, b)| (a - b).amax() > COSINE_TOL);
    if cosines_differ {
        let f = |o: &[Vector3<f64>; 2]| format!("{} {}", fmt3(&o[0]), fmt3(&o[1]));
        return Err(differ("ImageOrientationPatient", f(&reference.orientation), f(&s.orientation)));
    }
    Ok(())
}

/// Sorts one series' slices along the normal, checks them and returns them with the affine
/// (voxel -> RAS mm).
fn arrange(dir: &Path, mut slices: Vec<SliceHeader>) -> Result<(Vec<SliceHeader>, Matrix4<f64>), DrrError> {
    let Some(reference) = slices.first().cloned() else {
        return Err(DrrError::NoDicomFiles { dir: dir.to_path_buf() });
    };
    for s in &slices[1..] {
        check_same_grid(&reference, s)?;
    }
    let [row_dir, col_dir] = reference.orientation;
    let normal = row_dir.cross(&col_dir).normalize();
    let along = |s: &SliceHeader| s.position.dot(&normal);
    // Stable, so that the order (and the error naming duplicates) does not depend on the OS.
    slices.sort_by(|a, b| along(a).total_cmp(&along(b)));
    let n = slices.len();
    let step = if n == 1 {
        // A single slice has no other third spacing.
        let t = reference.thickness.ok_or_else(|| attr::SLICE_THICKNESS.missing_in(&reference.path))?;
        normal * t
    } else {
        let gaps: Vec<f64> = slices.windows(2).map(|w| along(&w[1]) - along(&w[0])).collect();
        for (w, gap) in slices.windows(2).zip(&gaps) {
            if *gap <= GAP_ABS_TOL_MM {
                return Err(DrrError::DuplicateSlices {
                    first: w[0].path.clone(),
                    second: w[1].path.clone(),
                    position_mm: along(&w[0]),
                });
            }
        }
        let mut sorted = gaps.clone();
        sorted.sort_by(f64::total_cmp);
        // The lower median: in a short series with one missing slice, the long gap is the odd one.
        let median = sorted[(sorted.len() - 1) / 2];
        let tol = GAP_ABS_TOL_MM.max(GAP_REL_TOL * median);
        for (w, gap) in slices.windows(2).zip(&gaps) {
            if (gap - median).abs() > tol {
                return Err(DrrError::UnevenSlices {
                    dir: dir.to_path_buf(),
                    first: w[0].path.clone(),
                    second: w[1].path.clone(),
                    gap_mm: *gap,
                    expected_mm: median,
                });
            }
        }
        // From the end slices rather than the normal, so that a tilted-gantry series (slices
        // sheared in-plane) keeps its exact positions.
        let first = slices[0].position;
        let step = (slices[n - 1].position - first) / (n - 1) as f64;
        for (k, s) in slices.iter().enumerate() {
            let predicted = first + step * k as f64;
            if (s.position - predicted).norm() > tol {
                return Err(DrrError::InconsistentSlices {
                    file: s.path.clone(),
                    reference: Box::new(slices[0].path.clone()),
                    what: "ImagePositionPatient (off the line through the first and last slices)",
                    expected: fmt3(&predicted),
                    got: fmt3(&s.position),
                });
            }
        }
        step
    };
    let [dr, dc] = reference.pixel_spacing;
    let mut lps = Matrix4::identity();
    lps.fixed_view_mut::<3, 1>(0, 0).copy_from(&(row_dir * dc));
    lps.fixed_view_mut::<3, 1>(0, 1).copy_from(&(col_dir * dr));
    lps.fixed_view_mut::<3, 1>(0, 2).copy_from(&step);
    lps.fixed_view_mut::<3, 1>(0, 3).copy_from(&slices[0].position);
    let ras = Matrix4::from_diagonal(&nalgebra::Vector4::new(-1.0, -1.0, 1.0, 1.0)) * lps;
    Ok((slices, ras))
}

/// Decodes one slice's pixels (rescaled to modality units) into `out` (row-major, `columns` fastest).
fn read_pixels(s: &SliceHeader, out: &mut [f32]) -> Result<(), DrrError> {
    let f = DicomFile::open(&s.path, MAX_SLICE_BYTES)?;
    if f.get(attr::PIXEL_DATA).is_none() {
        return Err(f.missing(attr::PIXEL_DATA).into());
    }
    let pixel_error = |e: &dyn std::error::Error| dicom_err(&s.path, format!("pixel data: {}", error_chain(e)));
    let decoded = f.object().decode_pixel_data().map_err(|e| pixel_error(&e))?;
    let values: Vec<f32> = decoded.to_vec().map_err(|e| pixel_error(&e))?;
    if values.len() != out.len() {
        return Err(dicom_err(
            &s.path,
            format!(
                "pixel data holds {} values, Rows x Columns = {} x {} needs {}",
                values.len(),
                s.rows,
                s.columns,
                out.len()
            ),
        ));
    }
    if let Some(index) = values.iter().position(|v| !v.is_finite()) {
        return Err(dicom_err(&s.path, format!("pixel {index} is not finite after rescaling")));
    }
    out.copy_from_slice(&values);
    Ok(())
}

fn series_uids(slices: &[SliceHeader]) -> Vec<String> {
    slices.iter().map(|s| s.series_uid.clone()).collect::<BTreeSet<_>>().into_iter().collect()
}

fn build(dir: &Path, slices: Vec<SliceHeader>) -> Result<Volume<f32>, DrrError> {
    let (slices, affine) = arrange(dir, slices)?;
    let (nx, ny) = (slices[0].columns as usize, slices[0].rows as usize);
    let per_slice = nx * ny;
    let dims = [nx, ny, slices.len()];
    let total = per_slice.saturating_mul(slices.len());
    if total > MAX_VOXELS {
        return Err(dicom_err(
            dir,
            format!("the series has {dims:?} = {total} voxels, more than the {MAX_VOXELS} rayemb reads (MAX_VOXELS)"),
        ));
    }
    let mut data = vec![0f32; total];
    let results: Vec<Result<(), DrrError>> =
        data.par_chunks_mut(per_slice).zip(slices.par_iter()).map(|(out, s)| read_pixels(s, out)).collect();
    results.into_iter().collect::<Result<(), DrrError>>()?;
    Volume::new(dims, data, affine)
}

impl Volume<f32> {
    /// Reads a CT from a directory of DICOM slices, one slice per file, in Hounsfield units
    /// (RescaleSlope / RescaleIntercept applied).
    ///
    /// **Which files.** Every regular file directly in `dir` (no recursion) that starts like a
    /// DICOM file (the `DICM` magic at byte 128); other files (a README, `.DS_Store`) are
    /// skipped, unless their name ends in `.dcm`, which makes them an error. DICOMDIR index files
    /// are skipped. The files must hold one series; several SeriesInstanceUIDs are
    /// [`DrrError::MultipleSeries`] (pick one with
    /// [`from_dicom_series_uid`](Self::from_dicom_series_uid)). Files are opened and their
    /// attributes read by [`rayemb_image::dicom`], the layer the X-ray reader uses: only
    /// uncompressed pixel data is decoded, and another transfer syntax, a missing or unusable
    /// attribute, or a length field larger than the file is a [`DrrError::Image`] naming the
    /// file.
    ///
    /// **Grid.** Every slice needs Rows, Columns, PixelSpacing, ImageOrientationPatient,
    /// ImagePositionPatient and PixelData, and all must agree on the first four
    /// ([`DrrError::InconsistentSlices`]). Voxel `(i, j, k)` is column `i`, row `j` of the
    /// `k`-th slice, the slices sorted by position along the normal `row × column` direction
    /// cosines, ascending (file names and InstanceNumbers do not matter). Gaps along the
    /// normal must equal their median within 1 % or 0.01 mm, whichever is larger
    /// ([`DrrError::UnevenSlices`] names the gap); two slices at one position are
    /// [`DrrError::DuplicateSlices`]. A single slice takes SliceThickness (else
    /// SpacingBetweenSlices) as its third spacing.
    ///
    /// **Frames.** The affine maps CT voxel coordinates to CT world in RAS+ mm, the frame of
    /// [`from_nifti`](Self::from_nifti) and of a NIfTI conversion of the same files (dcm2niix):
    /// `RAS = diag(-1, -1, 1) · LPS`, where the DICOM patient frame (LPS) puts voxel `(i, j, k)` at
    /// `IPP₀ + i·Δc·row_dir + j·Δr·col_dir + k·step` (`PixelSpacing = [Δr, Δc]`, `step` from the
    /// first to the last slice's ImagePositionPatient over `n − 1`, so a tilted-gantry series
    /// gives a sheared but exact affine).
    ///
    /// ```no_run
    /// let ct = rayemb_drr::Volume::from_dicom_series("data/dicom-vhf")?;
    /// assert_eq!(ct.dims(), [512, 512, 20]);
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    ///
    /// ```
    /// let dir = tempfile::tempdir()?;
    /// let err = rayemb_drr::Volume::from_dicom_series(dir.path()).unwrap_err();
    /// assert!(matches!(err, rayemb_drr::DrrError::NoDicomFiles { .. }));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn from_dicom_series(dir: impl AsRef<Path>) -> Result<Self, DrrError> {
        let dir = dir.as_ref();
        let slices = scan(dir)?;
        if slices.is_empty() {
            return Err(DrrError::NoDicomFiles { dir: dir.to_path_buf() });
        }
        let uids = series_uids(&slices);
        if uids.len() > 1 {
            return Err(DrrError::MultipleSeries { dir: dir.to_path_buf(), uids });
        }
        build(dir, slices)
    }

    /// Reads one series (by its SeriesInstanceUID) from a directory that may hold several; the
    /// files of the other series are skipped after their header. The rules and frames are
    /// those of [`from_dicom_series`](Self::from_dicom_series); a UID that is not there is
    /// [`DrrError::SeriesNotFound`], which lists the ones that are.
    ///
    /// ```no_run
    /// use rayemb_drr::{DrrError, Volume};
    /// let ct = match Volume::from_dicom_series("export/") {
    ///     Err(DrrError::MultipleSeries { uids, .. }) => Volume::from_dicom_series_uid("export/", &uids[0])?,
    ///     other => other?,
    /// };
    /// # Ok::<(), DrrError>(())
    /// ```
    pub fn from_dicom_series_uid(dir: impl AsRef<Path>, uid: &str) -> Result<Self, DrrError> {
        let dir = dir.as_ref();
        let slices = scan(dir)?;
        if slices.is_empty() {
            return Err(DrrError::NoDicomFiles { dir: dir.to_path_buf() });
        }
        let uid = uid.trim_matches(|c: char| c == '\0' || c == ' ');
        let available = series_uids(&slices);
        let chosen: Vec<SliceHeader> = slices.into_iter().filter(|s| s.series_uid == uid).collect();
        if chosen.is_empty() {
            return Err(DrrError::SeriesNotFound { dir: dir.to_path_buf(), uid: uid.to_string(), available });
        }
        build(dir, chosen)
    }

    /// Reads a CT from a path: a directory is a DICOM series
    /// ([`from_dicom_series`](Self::from_dicom_series)), anything else a NIfTI-1 file
    /// ([`from_nifti`](Self::from_nifti)). Both give CT world in RAS+ mm.
    ///
    /// ```no_run
    /// let nifti = rayemb_drr::Volume::open("data/cxr.nii.gz")?;
    /// let dicom = rayemb_drr::Volume::open("data/dicom-vhf")?;
    /// # Ok::<(), rayemb_drr::DrrError>(())
    /// ```
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DrrError> {
        let path = path.as_ref();
        if path.is_dir() { Self::from_dicom_series(path) } else { Self::from_nifti(path) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// What the headers of `n` evenly spaced axial slices of `rows` x `columns` pixels say.
    fn headers(n: usize, rows: u32, columns: u32) -> Vec<SliceHeader> {
        (0..n)
            .map(|k| SliceHeader {
                path: PathBuf::from(format!("slice{k}.dcm")),
                series_uid: "1.2.3".into(),
                rows,
                columns,
                pixel_spacing: [0.5, 0.5],
                orientation: [Vector3::x(), Vector3::y()],
                position: Vector3::new(0.0, 0.0, k as f64),
                thickness: Some(1.0),
            })
            .collect()
    }

    #[test]
    fn a_series_of_more_voxels_than_the_limit_is_refused_before_it_is_allocated() {
        // 9 slices of 8192 x 8192 pixels, each within the image limit, are 2^29 + 2^26 voxels;
        // the files do not exist, so reaching them would be an I/O error instead.
        let err = build(Path::new("series"), headers(9, 8192, 8192)).unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("603979776 voxels") && msg.contains("MAX_VOXELS"), "{msg}");
        // 8 of them are exactly the limit, and are read (here: the missing first file).
        let err = build(Path::new("series"), headers(8, 8192, 8192)).unwrap_err();
        assert!(
            matches!(&err, DrrError::Image(_) | DrrError::Io { .. }) && err.to_string().contains("slice0.dcm"),
            "{err}"
        );
    }
}
