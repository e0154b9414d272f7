//! DICOM series reading: synthetic series written with dicom-object (sorting along the normal,
//! the RAS affine of axial and oblique stacks, every refusal), and the Visible Human slices
//! against their NIfTI conversion (ignored by default: it needs `../shared/data`).

use std::path::{Path, PathBuf};

use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use rayemb_drr::nalgebra::{Matrix3, Matrix4, Point3, Rotation3, Vector3};
use rayemb_drr::{DrrError, Volume, nifti_bytes};
use rayemb_image::ImageError;

/// One synthetic CT slice; pixel `(col, row)` stores `hu(col, row) + 1024` with
/// RescaleIntercept -1024.
#[derive(Clone)]
struct Slice {
    series: String,
    instance: u32,
    rows: u16,
    columns: u16,
    /// `[between rows, between columns]`, DICOM's order.
    spacing: [f64; 2],
    iop: [f64; 6],
    ipp: [f64; 3],
    thickness: Option<f64>,
    /// Row-major, `columns` fastest.
    hu: Vec<i16>,
}

fn ds(values: &[f64]) -> PrimitiveValue {
    PrimitiveValue::Strs(values.iter().map(|v| format!("{v:.6}")).collect())
}

fn write_slice(path: &Path, s: &Slice) {
    let raw: Vec<u16> = s.hu.iter().map(|&v| (v + 1024) as u16).collect();
    let mut elements = vec![
        DataElement::new(tags::SOP_CLASS_UID, VR::UI, uids::CT_IMAGE_STORAGE),
        DataElement::new(tags::SOP_INSTANCE_UID, VR::UI, format!("{}.{}", s.series, s.instance)),
        DataElement::new(tags::MODALITY, VR::CS, "CT"),
        DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, s.series.as_str()),
        DataElement::new(tags::INSTANCE_NUMBER, VR::IS, s.instance.to_string()),
        DataElement::new(tags::IMAGE_POSITION_PATIENT, VR::DS, ds(&s.ipp)),
        DataElement::new(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, ds(&s.iop)),
        DataElement::new(tags::SAMPLES_PER_PIXEL, VR::US, PrimitiveValue::from(1u16)),
        DataElement::new(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
        DataElement::new(tags::ROWS, VR::US, PrimitiveValue::from(s.rows)),
        DataElement::new(tags::COLUMNS, VR::US, PrimitiveValue::from(s.columns)),
        DataElement::new(tags::PIXEL_SPACING, VR::DS, ds(&s.spacing)),
        DataElement::new(tags::BITS_ALLOCATED, VR::US, PrimitiveValue::from(16u16)),
        DataElement::new(tags::BITS_STORED, VR::US, PrimitiveValue::from(16u16)),
        DataElement::new(tags::HIGH_BIT, VR::US, PrimitiveValue::from(15u16)),
        DataElement::new(tags::PIXEL_REPRESENTATION, VR::US, PrimitiveValue::from(0u16)),
        DataElement::new(tags::RESCALE_INTERCEPT, VR::DS, ds(&[-1024.0])),
        DataElement::new(tags::RESCALE_SLOPE, VR::DS, ds(&[1.0])),
        DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(raw.into())),
    ];
    if let Some(t) = s.thickness {
        elements.push(DataElement::new(tags::SLICE_THICKNESS, VR::DS, ds(&[t])));
    }
    let file = InMemDicomObject::from_element_iter(elements)
        .with_meta(FileMetaTableBuilder::new().transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN))
        .unwrap_or_else(|e| panic!("{e}"));
    file.write_to_file(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

/// HU of voxel `(i, j, k)` in the synthetic series: distinct for every voxel, so any
/// transposition, flip or slice swap changes it.
fn hu(i: usize, j: usize, k: usize) -> i16 {
    (100 * k + 10 * j + i) as i16
}

const AXIAL: [f64; 6] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];

/// A stack of `positions.len()` slices, 4 columns x 3 rows, slice `k` at `positions[k]` with
/// the values `hu(_, _, k)`.
fn stack(series: &str, iop: [f64; 6], positions: &[[f64; 3]]) -> Vec<Slice> {
    let (columns, rows) = (4u16, 3u16);
    positions
        .iter()
        .enumerate()
        .map(|(k, ipp)| Slice {
            series: series.to_string(),
            instance: k as u32 + 1,
            rows,
            columns,
            spacing: [0.5, 0.75],
            iop,
            ipp: *ipp,
            thickness: Some(2.5),
            hu: (0..rows as usize).flat_map(|j| (0..columns as usize).map(move |i| hu(i, j, k))).collect(),
        })
        .collect()
}

/// Writes slice `k` as `names[k]`.
fn write_all(dir: &Path, slices: &[Slice], names: &[&str]) -> Vec<PathBuf> {
    assert_eq!(slices.len(), names.len());
    slices
        .iter()
        .zip(names)
        .map(|(s, n)| {
            let p = dir.join(n);
            write_slice(&p, s);
            p
        })
        .collect()
}

fn tempdir() -> tempfile::TempDir {
    tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"))
}

fn read(dir: &Path) -> Volume<f32> {
    Volume::from_dicom_series(dir).unwrap_or_else(|e| panic!("{e}"))
}

fn assert_values(v: &Volume<f32>) {
    let [nx, ny, nz] = v.dims();
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                assert_eq!(v.get(i, j, k), f32::from(hu(i, j, k)), "voxel ({i}, {j}, {k})");
            }
        }
    }
}

fn assert_affine_close(got: &Matrix4<f64>, expected: &Matrix4<f64>, tol: f64) {
    let diff = (got - expected).abs().max();
    assert!(diff <= tol, "affine\n{got}\nexpected\n{expected}\n(max difference {diff:e})");
}

/// Files written so that neither their names nor their instance numbers give the slice order:
/// slice `k` (by position) goes to `names[k]`.
const SHUFFLED: [&str; 3] = ["b.dcm", "c.dcm", "a.dcm"];

#[test]
fn an_axial_series_in_shuffled_files_reads_sorted_with_the_ras_affine() {
    let dir = tempdir();
    let mut slices = stack("1.2.3.1", AXIAL, &[[-10.0, 20.0, 30.0], [-10.0, 20.0, 32.5], [-10.0, 20.0, 35.0]]);
    // Instance numbers that disagree with the positions must not matter.
    for (s, n) in slices.iter_mut().zip([3, 1, 2]) {
        s.instance = n;
    }
    write_all(dir.path(), &slices, &SHUFFLED);
    let v = read(dir.path());
    assert_eq!(v.dims(), [4, 3, 3]);
    assert_values(&v);
    // Column spacing (0.75) along i, row spacing (0.5) along j, LPS x and y negated.
    #[rustfmt::skip]
    let expected = Matrix4::new(
        -0.75, 0.0, 0.0, 10.0,
        0.0, -0.5, 0.0, -20.0,
        0.0, 0.0, 2.5, 30.0,
        0.0, 0.0, 0.0, 1.0,
    );
    assert_affine_close(v.voxel_to_world(), &expected, 1e-9);
    let s = v.spacing();
    assert!((s[0] - 0.75).abs() < 1e-12 && (s[1] - 0.5).abs() < 1e-12 && (s[2] - 2.5).abs() < 1e-12, "{s:?}");
    // Volume::open takes the same directory.
    assert_eq!(Volume::open(dir.path()).unwrap_or_else(|e| panic!("{e}")), v);
}

#[test]
fn oblique_series_get_the_direction_cosines_times_spacing_in_ras() {
    let rotations = [
        Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians()),
        Rotation3::from_axis_angle(&Vector3::z_axis(), 30f64.to_radians())
            * Rotation3::from_axis_angle(&Vector3::x_axis(), 20f64.to_radians()),
    ];
    for r in rotations {
        let (row_dir, col_dir) = (r * Vector3::x(), r * Vector3::y());
        let normal = row_dir.cross(&col_dir);
        let iop = [row_dir.x, row_dir.y, row_dir.z, col_dir.x, col_dir.y, col_dir.z];
        let origin = Vector3::new(5.0, -7.0, 11.0);
        let gap = 1.25;
        let positions: Vec<[f64; 3]> = (0..3).map(|k| (origin + normal * (gap * k as f64)).into()).collect();
        let dir = tempdir();
        write_all(dir.path(), &stack("1.2.3.2", iop, &positions), &SHUFFLED);
        let v = read(dir.path());
        assert_eq!(v.dims(), [4, 3, 3]);
        assert_values(&v);
        let lps_to_ras = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
        let mut expected = Matrix4::identity();
        expected.fixed_view_mut::<3, 1>(0, 0).copy_from(&(lps_to_ras * row_dir * 0.75));
        expected.fixed_view_mut::<3, 1>(0, 1).copy_from(&(lps_to_ras * col_dir * 0.5));
        expected.fixed_view_mut::<3, 1>(0, 2).copy_from(&(lps_to_ras * normal * gap));
        expected.fixed_view_mut::<3, 1>(0, 3).copy_from(&(lps_to_ras * origin));
        // DS values carry 6 decimals.
        assert_affine_close(v.voxel_to_world(), &expected, 1e-5);
        // The last voxel is where DICOM puts it: IPP + i Δc row + j Δr col of the last slice.
        let lps = Vector3::from(positions[2]) + row_dir * (3.0 * 0.75) + col_dir * (2.0 * 0.5);
        let world = v.voxel_to_world_point(&Point3::new(3.0, 2.0, 2.0));
        assert!((world.coords - lps_to_ras * lps).norm() < 1e-5, "{world} vs {}", lps_to_ras * lps);
    }
}

#[test]
fn a_single_slice_takes_its_thickness() {
    let dir = tempdir();
    write_all(dir.path(), &stack("1.2.3.3", AXIAL, &[[0.0, 0.0, 7.0]]), &["only.dcm"]);
    let v = read(dir.path());
    assert_eq!(v.dims(), [4, 3, 1]);
    assert_values(&v);
    assert!((v.spacing()[2] - 2.5).abs() < 1e-12, "{:?}", v.spacing());

    let dir = tempdir();
    let mut slices = stack("1.2.3.3", AXIAL, &[[0.0, 0.0, 7.0]]);
    slices[0].thickness = None;
    write_all(dir.path(), &slices, &["only.dcm"]);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(
        matches!(
            err,
            DrrError::Image(ImageError::MissingElement { name: "SliceThickness", tag: (0x0018, 0x0050), .. })
        ),
        "{err}"
    );
}

#[test]
fn uneven_spacing_is_refused_naming_the_gap() {
    let dir = tempdir();
    let z = [0.0, 1.0, 2.0, 3.5, 4.5];
    let positions: Vec<[f64; 3]> = z.iter().map(|z| [0.0, 0.0, *z]).collect();
    let paths = write_all(dir.path(), &stack("1.2.3.4", AXIAL, &positions), &["1", "2", "3", "4", "5"]);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    match &err {
        DrrError::UnevenSlices { first, second, gap_mm, expected_mm, .. } => {
            assert_eq!((first, second), (&paths[2], &paths[3]));
            assert!((gap_mm - 1.5).abs() < 1e-9 && (expected_mm - 1.0).abs() < 1e-9, "{err}");
        }
        other => panic!("expected UnevenSlices, got {other}"),
    }
    assert!(err.to_string().contains("1.5 mm"), "{err}");

    // Within the tolerance (DS rounding) the series reads.
    let dir = tempdir();
    let positions: Vec<[f64; 3]> = [0.0, 1.0, 2.004].iter().map(|z| [0.0, 0.0, *z]).collect();
    write_all(dir.path(), &stack("1.2.3.4", AXIAL, &positions), &SHUFFLED);
    assert_eq!(read(dir.path()).dims(), [4, 3, 3]);
}

#[test]
fn duplicate_positions_are_refused() {
    let dir = tempdir();
    let positions = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]];
    write_all(dir.path(), &stack("1.2.3.5", AXIAL, &positions), &SHUFFLED);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(matches!(err, DrrError::DuplicateSlices { position_mm, .. } if (position_mm - 1.0).abs() < 1e-9), "{err}");
}

#[test]
fn two_series_are_refused_with_both_uids_and_either_can_be_picked() {
    let dir = tempdir();
    let a = stack("1.2.3.20", AXIAL, &[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]);
    let b = stack("1.2.3.10", AXIAL, &[[0.0, 0.0, 5.0], [0.0, 0.0, 7.0], [0.0, 0.0, 9.0]]);
    write_all(dir.path(), &a, &["a1.dcm", "a2.dcm"]);
    write_all(dir.path(), &b, &["b1.dcm", "b2.dcm", "b3.dcm"]);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    match &err {
        DrrError::MultipleSeries { uids, .. } => assert_eq!(uids, &["1.2.3.10", "1.2.3.20"]),
        other => panic!("expected MultipleSeries, got {other}"),
    }
    assert!(err.to_string().contains("1.2.3.10") && err.to_string().contains("1.2.3.20"), "{err}");

    let va = Volume::from_dicom_series_uid(dir.path(), "1.2.3.20").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(va.dims(), [4, 3, 2]);
    assert!((va.spacing()[2] - 1.0).abs() < 1e-9);
    let vb = Volume::from_dicom_series_uid(dir.path(), "1.2.3.10").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(vb.dims(), [4, 3, 3]);
    assert!((vb.voxel_to_world()[(2, 3)] - 5.0).abs() < 1e-9 && (vb.spacing()[2] - 2.0).abs() < 1e-9);
    assert_values(&vb);

    let err = Volume::from_dicom_series_uid(dir.path(), "9.9").unwrap_err();
    assert!(matches!(&err, DrrError::SeriesNotFound { available, .. } if available.len() == 2), "{err}");
}

#[test]
fn empty_directories_and_directories_without_dicom_are_refused() {
    let dir = tempdir();
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(matches!(&err, DrrError::NoDicomFiles { dir: d } if d == dir.path()), "{err}");

    std::fs::write(dir.path().join("README.txt"), "not DICOM").unwrap_or_else(|e| panic!("{e}"));
    std::fs::create_dir(dir.path().join("sub")).unwrap_or_else(|e| panic!("{e}"));
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(matches!(err, DrrError::NoDicomFiles { .. }), "{err}");

    // ... while beside a series the stray files are skipped.
    write_all(dir.path(), &stack("1.2.3.6", AXIAL, &[[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]), &SHUFFLED);
    assert_values(&read(dir.path()));

    let missing = dir.path().join("does-not-exist");
    assert!(matches!(Volume::from_dicom_series(&missing), Err(DrrError::Io { .. })));
}

#[test]
fn truncated_files_are_refused_naming_the_file() {
    let positions = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]];
    let slices = stack("1.2.3.7", AXIAL, &positions);
    let dir = tempdir();
    let paths = write_all(dir.path(), &slices, &SHUFFLED);
    let whole = std::fs::read(&paths[1]).unwrap_or_else(|e| panic!("{e}"));
    // Every cut: before the DICM magic, in the file meta, between and inside header elements,
    // inside the pixel data. None may read as a (smaller) valid slice.
    for cut in 0..whole.len() {
        std::fs::write(&paths[1], &whole[..cut]).unwrap_or_else(|e| panic!("{e}"));
        let err = Volume::from_dicom_series(dir.path()).unwrap_err();
        let names_it = match &err {
            DrrError::Dicom { path, .. }
            | DrrError::Image(
                ImageError::Decode { path, .. } | ImageError::MissingElement { path, name: "PixelData", .. },
            ) => path == &paths[1],
            _ => false,
        };
        assert!(names_it, "cut at {cut} of {}: {err}", whole.len());
    }
    std::fs::write(&paths[1], &whole).unwrap_or_else(|e| panic!("{e}"));
    assert_values(&read(dir.path()));
}

/// Rewrites the transfer syntax UID in a file's meta group (same length, so nothing else moves).
fn patch_transfer_syntax(path: &Path, from: &str, to: &str) {
    assert_eq!(from.len(), to.len());
    let mut bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{e}"));
    let at = bytes[..400].windows(from.len()).position(|w| w == from.as_bytes());
    let at = at.unwrap_or_else(|| panic!("{from} not in the meta group"));
    bytes[at..at + to.len()].copy_from_slice(to.as_bytes());
    std::fs::write(path, bytes).unwrap_or_else(|e| panic!("{e}"));
}

#[test]
fn compressed_transfer_syntaxes_are_refused_naming_them() {
    let dir = tempdir();
    let positions = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]];
    let paths = write_all(dir.path(), &stack("1.2.3.8", AXIAL, &positions), &SHUFFLED);
    patch_transfer_syntax(&paths[2], uids::EXPLICIT_VR_LITTLE_ENDIAN, uids::RLE_LOSSLESS);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    match &err {
        DrrError::Image(ImageError::UnsupportedTransferSyntax { path, uid, name }) => {
            assert_eq!(path, &paths[2]);
            assert_eq!(uid, "1.2.840.10008.1.2.5");
            assert_eq!(name, "RLE Lossless");
        }
        other => panic!("expected UnsupportedTransferSyntax, got {other}"),
    }
    assert!(err.to_string().contains("RLE Lossless"), "{err}");
}

/// A slice whose PixelData length field claims 4 GB: refused from the bytes on disk, before
/// dicom-object allocates what the field says (it reached 4.1 GB of memory before the guard).
#[test]
fn a_length_field_claiming_gigabytes_is_refused_before_any_allocation() {
    let dir = tempdir();
    let positions = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]];
    let paths = write_all(dir.path(), &stack("1.2.3.9", AXIAL, &positions), &SHUFFLED);
    let mut bytes = std::fs::read(&paths[1]).unwrap_or_else(|e| panic!("{e}"));
    // Pixel data (7FE0,0010) OW, explicit VR little endian: 2 reserved bytes, then a 4-byte length.
    let at = bytes.windows(6).position(|w| w == [0xE0, 0x7F, 0x10, 0x00, b'O', b'W']);
    let at = at.unwrap_or_else(|| panic!("no OW pixel data"));
    bytes[at + 8..at + 12].copy_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
    std::fs::write(&paths[1], &bytes).unwrap_or_else(|e| panic!("{e}"));
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    match &err {
        DrrError::Image(ImageError::Decode { path, reason, .. }) => {
            assert_eq!(path, &paths[1]);
            assert!(reason.contains("(7FE0,0010)") && reason.contains("4294967280"), "{reason}");
        }
        other => panic!("expected a Dicom error naming the slice, got {other}"),
    }
}

#[test]
fn a_file_meta_element_claiming_more_bytes_than_the_file_is_refused_before_it_is_read() {
    // Found by tests/fuzz_smoke.rs: the meta group was parsed without the length guard, and
    // MediaStorageSOPClassUID's VR turned from UI into OB made the parser take the UID's first
    // characters for a 4-byte length and allocate 740 MB for an 8 kB file.
    let dir = tempdir();
    let positions = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
    let paths = write_all(dir.path(), &stack("1.2.3.9", AXIAL, &positions), &["a.dcm", "b.dcm"]);
    let mut bytes = std::fs::read(&paths[0]).unwrap_or_else(|e| panic!("{e}"));
    let at = bytes.windows(6).position(|w| w == [0x02, 0x00, 0x02, 0x00, b'U', b'I']);
    let at = at.unwrap_or_else(|| panic!("no MediaStorageSOPClassUID"));
    bytes[at + 4..at + 6].copy_from_slice(b"OB");
    std::fs::write(&paths[0], &bytes).unwrap_or_else(|e| panic!("{e}"));
    match Volume::from_dicom_series(dir.path()).unwrap_err() {
        DrrError::Image(ImageError::Decode { path, reason, .. }) => {
            assert_eq!(path, paths[0]);
            assert!(reason.contains("(0002,0002)") && reason.contains("declares"), "{reason}");
        }
        other => panic!("expected the length guard's error, got {other}"),
    }
}

#[test]
fn slices_claiming_more_pixels_than_they_hold_or_than_the_limit_are_refused_before_the_volume_is_allocated() {
    let positions = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]];
    for (rows, columns) in [(64, 64), (65535, 65535)] {
        let dir = tempdir();
        // Every slice claims `rows x columns`, with the 3 x 4 pixels of the stack.
        let slices: Vec<Slice> =
            stack("1.2.3.9", AXIAL, &positions).into_iter().map(|s| Slice { rows, columns, ..s }).collect();
        let paths = write_all(dir.path(), &slices, &SHUFFLED);
        let err = Volume::from_dicom_series(dir.path()).unwrap_err();
        let msg = err.to_string();
        match (&err, rows) {
            (DrrError::Image(ImageError::Decode { path, reason, .. }), 64) => {
                assert!(paths.contains(path), "{msg}");
                assert!(reason.contains("PixelData holds 24 bytes") && reason.contains("needs 8192"), "{reason}");
            }
            (DrrError::Image(ImageError::TooLarge { path, height: 65535, width: 65535, .. }), 65535) => {
                assert!(paths.contains(path) && msg.contains("MAX_PIXELS"), "{msg}");
            }
            _ => panic!("{rows} x {columns}: {msg}"),
        }
    }
}

#[test]
fn slices_on_another_grid_or_without_a_position_are_refused() {
    let positions = [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 2.0]];
    let base = stack("1.2.3.9", AXIAL, &positions);

    let dir = tempdir();
    let mut slices = base.clone();
    slices[1].spacing = [0.5, 0.8];
    let paths = write_all(dir.path(), &slices, &SHUFFLED);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(
        matches!(&err, DrrError::InconsistentSlices { file, what: "PixelSpacing", .. } if file == &paths[1]),
        "{err}"
    );

    let dir = tempdir();
    let mut slices = base.clone();
    slices[0].iop = [0.0, 1.0, 0.0, 1.0, 0.0, 0.0];
    write_all(dir.path(), &slices, &SHUFFLED);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(matches!(err, DrrError::InconsistentSlices { what: "ImageOrientationPatient", .. }), "{err}");

    let dir = tempdir();
    let mut slices = base.clone();
    slices[2].ipp = [3.0, 0.0, 2.0]; // evenly spaced along z, but shifted sideways
    write_all(dir.path(), &slices, &SHUFFLED);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(matches!(err, DrrError::InconsistentSlices { .. }), "{err}");

    let dir = tempdir();
    let mut slices = base.clone();
    slices[0].iop = [1.0, 0.0, 0.0, 1.0, 0.0, 0.0];
    write_all(dir.path(), &slices, &SHUFFLED);
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(
        matches!(err, DrrError::Image(ImageError::InvalidElement { name: "ImageOrientationPatient", .. })),
        "{err}"
    );

    // A slice without ImagePositionPatient.
    let dir = tempdir();
    let paths = write_all(dir.path(), &base, &SHUFFLED);
    let file = dicom_object::open_file(&paths[0]).unwrap_or_else(|e| panic!("{e}"));
    let meta = file.meta().clone();
    let mut obj = file.into_inner();
    assert!(obj.remove_element(tags::IMAGE_POSITION_PATIENT));
    obj.with_exact_meta(meta).write_to_file(&paths[0]).unwrap_or_else(|e| panic!("{e}"));
    let err = Volume::from_dicom_series(dir.path()).unwrap_err();
    assert!(
        matches!(&err, DrrError::Image(ImageError::MissingElement { path, name: "ImagePositionPatient", .. }) if path == &paths[0]),
        "{err}"
    );
}

#[test]
fn open_reads_nifti_files_and_dicom_directories() {
    let dir = tempdir();
    let v = Volume::filled([3, 2, 2], 1.5f32, Matrix4::new_scaling(2.0)).unwrap_or_else(|e| panic!("{e}"));
    let path = dir.path().join("ct.nii");
    std::fs::write(&path, nifti_bytes(&v)).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(Volume::open(&path).unwrap_or_else(|e| panic!("{e}")), v);
    let err = Volume::open(dir.path()).unwrap_err();
    assert!(matches!(err, DrrError::NoDicomFiles { .. }), "a directory is a DICOM series: {err}");
}

const VHF_DICOM: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data/dicom-vhf");
const VHF_NIFTI: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../shared/data/vhf.nii.gz");

/// vhf.961-vhf.980 are 20 of the 150 slices that vhf.nii.gz was converted from: the series
/// must read as slices k0..k0+20 of the NIfTI, voxel for voxel, with the NIfTI's affine moved
/// by k0 slices.
#[test]
#[ignore = "needs ../shared/data (dicom-vhf and vhf.nii.gz); run with --ignored"]
fn visible_human_series_matches_its_nifti_conversion() {
    let dicom = Volume::from_dicom_series(VHF_DICOM).unwrap_or_else(|e| panic!("{VHF_DICOM}: {e}"));
    let nifti = Volume::from_nifti(VHF_NIFTI).unwrap_or_else(|e| panic!("{VHF_NIFTI}: {e}"));
    assert_eq!(dicom.dims(), [512, 512, 20]);
    assert_eq!(nifti.dims(), [512, 512, 150]);
    let s = dicom.spacing();
    assert!(s.iter().all(|s| (s - 1.0).abs() < 1e-9), "{s:?}");

    // Where the series' first voxel lies in the NIfTI's grid.
    let first = nifti.world_to_voxel_point(&dicom.voxel_to_world_point(&Point3::origin()));
    let k0 = first.z.round();
    assert!((first - Point3::new(0.0, 0.0, k0)).norm() < 1e-6, "first voxel at NIfTI voxel {first}");
    // vhf.961 has ImagePositionPatient z = 960 mm and the NIfTI's sform starts at 900 mm.
    assert_eq!(k0, 60.0);
    let shifted = nifti.voxel_to_world() * Matrix4::new_translation(&Vector3::new(0.0, 0.0, k0));
    assert_affine_close(dicom.voxel_to_world(), &shifted, 1e-6);

    let k0 = k0 as usize;
    let per_slice = 512 * 512;
    let ours = dicom.data();
    let theirs = &nifti.data()[k0 * per_slice..(k0 + 20) * per_slice];
    let mismatches = ours.iter().zip(theirs).filter(|(a, b)| a != b).count();
    assert_eq!(mismatches, 0, "voxels that differ from vhf.nii.gz slices {k0}..{}", k0 + 20);
    let (lo, hi) = dicom.min_max();
    assert!(lo <= -1000.0 && hi > 1000.0, "HU range {lo}..{hi}: air and bone");
    // A neighbouring window differs, so the match above pins k0.
    let off_by_one = &nifti.data()[(k0 + 1) * per_slice..(k0 + 21) * per_slice];
    assert!(ours.iter().zip(off_by_one).any(|(a, b)| a != b));
}
