//! `XrayFile::read` on files written here by independent writers (the `image` crate, npyz,
//! dicom-object) and by this crate's own writers, plus the errors of broken files.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use dicom_core::value::PixelFragmentSequence;
use dicom_core::{DataElement, PrimitiveValue, Tag, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use npyz::WriterBuilder;
use rayemb_image::{
    DicomXrayOptions, Image, ImageError, IntensityRelationship, Photometric, PngOptions, Window, XrayFile, XrayFormat,
    XrayMeta,
};

/// Retired (its dictionary constant is deprecated) but still read.
const EXPLICIT_VR_BIG_ENDIAN: &str = "1.2.840.10008.1.2.2";

fn write_image(path: &Path, img: image::DynamicImage, format: image::ImageFormat) {
    img.save_with_format(path, format).unwrap();
}

fn npy_bytes<T: npyz::AutoSerialize + Clone>(shape: &[u64], data: &[T], order: npyz::Order) -> Vec<u8> {
    let mut out = Vec::new();
    let mut w =
        npyz::WriteOptions::new().default_dtype().shape(shape).order(order).writer(&mut out).begin_nd().unwrap();
    w.extend(data.iter().cloned()).unwrap();
    w.finish().unwrap();
    out
}

/// A DICOM file built element by element with dicom-object, independently of
/// `Image::save_dicom`, in transfer syntax `ts`.
fn dicom_file(ts: &str, elements: Vec<DataElement<InMemDicomObject, Vec<u8>>>) -> Vec<u8> {
    let mut obj = InMemDicomObject::new_empty();
    obj.put(DataElement::new(tags::SOP_CLASS_UID, VR::UI, PrimitiveValue::from("1.2.840.10008.5.1.4.1.1.7")));
    obj.put(DataElement::new(tags::SOP_INSTANCE_UID, VR::UI, PrimitiveValue::from("2.25.1234")));
    for e in elements {
        obj.put(e);
    }
    let file = obj.with_meta(FileMetaTableBuilder::new().transfer_syntax(ts)).unwrap();
    let mut out = Vec::new();
    file.write_all(&mut out).unwrap();
    out
}

fn us(tag: Tag, v: u16) -> DataElement<InMemDicomObject, Vec<u8>> {
    DataElement::new(tag, VR::US, PrimitiveValue::from(v))
}

fn text(tag: Tag, vr: VR, v: &str) -> DataElement<InMemDicomObject, Vec<u8>> {
    DataElement::new(tag, vr, PrimitiveValue::from(v))
}

/// The image attributes of a grey `rows x cols` image of `bits`-bit samples.
fn grey_attributes(rows: u16, cols: u16, bits: u16, signed: bool) -> Vec<DataElement<InMemDicomObject, Vec<u8>>> {
    vec![
        us(tags::SAMPLES_PER_PIXEL, 1),
        text(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
        us(tags::ROWS, rows),
        us(tags::COLUMNS, cols),
        us(tags::BITS_ALLOCATED, bits),
        us(tags::BITS_STORED, bits),
        us(tags::HIGH_BIT, bits - 1),
        us(tags::PIXEL_REPRESENTATION, u16::from(signed)),
    ]
}

/// `XrayMeta` is `#[non_exhaustive]`: built outside the crate by changing a new one.
fn meta(format: XrayFormat, change: impl FnOnce(&mut XrayMeta)) -> XrayMeta {
    let mut m = XrayMeta::new(format);
    change(&mut m);
    m
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

#[test]
fn png_8_and_16_bit_read_as_stored() {
    let dir = tempfile::tempdir().unwrap();
    let p8 = dir.path().join("a.png");
    let raw8 = vec![0u8, 200, 17, 255, 1, 128];
    write_image(&p8, image::GrayImage::from_raw(3, 2, raw8.clone()).unwrap().into(), image::ImageFormat::Png);
    let x = XrayFile::read(&p8).unwrap();
    assert_eq!((x.image.height(), x.image.width()), (2, 3));
    assert_eq!(x.image.data(), raw8.iter().map(|&v| f32::from(v)).collect::<Vec<_>>().as_slice());
    assert_eq!(x.image.get(0, 1), 200.0);
    assert_eq!(x.meta, meta(XrayFormat::Png, |m| m.bits_stored = Some(8)));

    let p16 = dir.path().join("b.png");
    let raw16 = vec![40000u16, 0, 65535, 1, 4095, 30000];
    let img16 = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 3, raw16.clone()).unwrap();
    write_image(&p16, img16.into(), image::ImageFormat::Png);
    let x = XrayFile::read(&p16).unwrap();
    assert_eq!((x.image.height(), x.image.width()), (3, 2));
    assert_eq!(x.image.get(0, 0), 40000.0);
    assert_eq!(x.image.data(), raw16.iter().map(|&v| f32::from(v)).collect::<Vec<_>>().as_slice());
    assert_eq!(x.meta.bits_stored, Some(16));
    assert_eq!(x.meta.format, XrayFormat::Png);
}

#[test]
fn save_png_sixteen_bit_raw_window_round_trips_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let values: Vec<f32> = (0..64u32).map(|i| ((i * 1031 + 7) % 65536) as f32).chain([0.0, 65535.0]).collect();
    let img = Image::new(2, 33, values).unwrap();
    let path = dir.path().join("raw.png");
    let options = PngOptions::default().with_sixteen_bit(true).with_window(Window::Range { lo: 0.0, hi: 65535.0 });
    img.save_png(&path, &options).unwrap();
    assert_eq!(XrayFile::read(&path).unwrap().image, img);
}

#[test]
fn tiff_16_bit_and_grey_rgb_float_read_as_stored() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.tif");
    let raw = vec![12u16, 65535, 40000, 0];
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(2, 2, raw.clone()).unwrap();
    write_image(&path, img.into(), image::ImageFormat::Tiff);
    let x = XrayFile::read(&path).unwrap();
    assert_eq!(x.image.data(), &[12.0, 65535.0, 40000.0, 0.0]);
    assert_eq!(x.meta, meta(XrayFormat::Tiff, |m| m.bits_stored = Some(16)));

    // 32-bit float: the image crate decodes RGB float TIFF; equal channels are grey.
    let fpath = dir.path().join("f.tif");
    let rgb: Vec<f32> = [-1.5f32, 0.25, 1e6].iter().flat_map(|&v| [v, v, v]).collect();
    let fimg = image::ImageBuffer::<image::Rgb<f32>, _>::from_raw(3, 1, rgb).unwrap();
    write_image(&fpath, fimg.into(), image::ImageFormat::Tiff);
    let x = XrayFile::read(&fpath).unwrap();
    assert_eq!(x.image.data(), &[-1.5, 0.25, 1e6]);
    assert_eq!(x.meta.bits_stored, None);
}

#[test]
fn colour_png_is_an_error_and_grey_rgb_is_grey() {
    let dir = tempfile::tempdir().unwrap();
    let grey = dir.path().join("grey.png");
    let raw = vec![10u8, 10, 10, 99, 99, 99];
    write_image(&grey, image::RgbImage::from_raw(2, 1, raw).unwrap().into(), image::ImageFormat::Png);
    assert_eq!(XrayFile::read(&grey).unwrap().image.data(), &[10.0, 99.0]);

    let colour = dir.path().join("colour.png");
    let raw = vec![10u8, 10, 10, 99, 98, 99];
    write_image(&colour, image::RgbImage::from_raw(2, 1, raw).unwrap().into(), image::ImageFormat::Png);
    let err = XrayFile::read(&colour).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, ImageError::Colour { format: XrayFormat::Png, .. }), "{msg}");
    assert!(msg.contains("colour.png") && msg.contains("greyscale") && msg.contains("column 1"), "{msg}");
}

#[test]
fn unknown_and_unreadable_files_are_errors_naming_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let gif = write(dir.path(), "scan.gif", b"GIF89a\x01\x00\x01\x00");
    let err = XrayFile::read(&gif).unwrap_err();
    assert!(matches!(err, ImageError::UnknownFormat { ref path } if path == &gif), "{err}");
    assert!(err.to_string().contains("scan.gif") && err.to_string().contains("not a recognised"), "{err}");
    let empty = write(dir.path(), "empty.dcm", b"");
    assert!(matches!(XrayFile::read(&empty), Err(ImageError::UnknownFormat { .. })));
    let missing = dir.path().join("missing.png");
    assert!(matches!(XrayFile::read(&missing), Err(ImageError::Io { ref path, .. }) if path == &missing));
    // A PNG signature followed by garbage: a decode error, not a panic.
    let broken = write(dir.path(), "broken.png", b"\x89PNG\r\n\x1a\ngarbage");
    assert!(matches!(XrayFile::read(&broken), Err(ImageError::Decode { format: XrayFormat::Png, .. })));
}

#[test]
fn npy_arrays_of_each_dtype_and_order() {
    let c = npyz::Order::C;
    let x = XrayFile::from_bytes(&npy_bytes(&[2, 3], &[0.5f32, -1.0, 2.0, 3.0, 1e-3, 7.0], c)).unwrap();
    assert_eq!((x.image.height(), x.image.width()), (2, 3));
    assert_eq!(x.image.data(), &[0.5, -1.0, 2.0, 3.0, 1e-3, 7.0]);
    assert_eq!(x.meta, XrayMeta::default());

    let x = XrayFile::from_bytes(&npy_bytes(&[1, 3], &[0u16, 40000, 65535], c)).unwrap();
    assert_eq!(x.image.data(), &[0.0, 40000.0, 65535.0]);
    let x = XrayFile::from_bytes(&npy_bytes(&[1, 2], &[-1024i16, 3071], c)).unwrap();
    assert_eq!(x.image.data(), &[-1024.0, 3071.0]);
    let x = XrayFile::from_bytes(&npy_bytes(&[2, 1], &[255u8, 3], c)).unwrap();
    assert_eq!(x.image.data(), &[255.0, 3.0]);
    let x = XrayFile::from_bytes(&npy_bytes(&[1, 2], &[-70000i32, 5], c)).unwrap();
    assert_eq!(x.image.data(), &[-70000.0, 5.0]);
    // Fortran order: the file holds column 0 first; the image is row-major.
    let f = npy_bytes(&[2, 3], &[0.0f64, 3.0, 1.0, 4.0, 2.0, 5.0], npyz::Order::Fortran);
    let x = XrayFile::from_bytes(&f).unwrap();
    assert_eq!(x.image.data(), &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    // A file on disk goes the same way.
    let dir = tempfile::tempdir().unwrap();
    let path = write(dir.path(), "a.npy", &npy_bytes(&[1, 1], &[9.0f32], c));
    assert_eq!(XrayFile::read(&path).unwrap().image.data(), &[9.0]);
}

#[test]
fn npy_other_shapes_and_dtypes_are_typed_errors() {
    let c = npyz::Order::C;
    let err = XrayFile::from_bytes(&npy_bytes(&[4], &[1.0f32; 4], c)).unwrap_err();
    assert!(matches!(err, ImageError::UnsupportedShape { ref shape, .. } if shape == &[4]), "{err}");
    let err = XrayFile::from_bytes(&npy_bytes(&[2, 2, 1], &[1.0f32; 4], c)).unwrap_err();
    assert!(matches!(err, ImageError::UnsupportedShape { ref shape, .. } if shape == &[2, 2, 1]), "{err}");
    assert!(err.to_string().contains("[2, 2, 1]"), "{err}");
    let err = XrayFile::from_bytes(&npy_bytes(&[1, 2], &[1i64, 2], c)).unwrap_err();
    assert!(matches!(err, ImageError::UnsupportedPixelType { format: XrayFormat::Npy, .. }), "{err}");
    assert!(err.to_string().contains("i8"), "{err}");
    // Data cut short: a decode error.
    let full = npy_bytes(&[4, 4], &[1.0f32; 16], c);
    let err = XrayFile::from_bytes(&full[..full.len() - 5]).unwrap_err();
    assert!(matches!(err, ImageError::Decode { format: XrayFormat::Npy, .. }), "{err}");
}

fn full_options() -> DicomXrayOptions {
    DicomXrayOptions::default()
        .with_photometric(Photometric::Monochrome1)
        .with_bits_stored(12)
        .with_pixel_spacing_mm([0.2, 0.3])
        .with_source_to_detector_mm(1020.0)
        .with_source_to_patient_mm(765.5)
        .with_positioner_angles_deg(-31.5, 12.25)
        .with_intensity_relationship(IntensityRelationship::Lin, -1)
        .with_rescale(2.0, -100.0)
}

#[test]
fn dicom_written_here_reads_back_with_all_meta() {
    let dir = tempfile::tempdir().unwrap();
    // Values on the rescale grid (2 * stored - 100) within 12 bits come back exactly.
    let values: Vec<f32> = (0..48u32).map(|i| (2 * ((i * 331) % 4096)) as f32 - 100.0).collect();
    let img = Image::new(6, 8, values).unwrap();
    let path = dir.path().join("x.dcm");
    img.save_dicom(&path, &full_options()).unwrap();
    let x = XrayFile::read(&path).unwrap();
    assert_eq!(x.image, img);
    let expected = meta(XrayFormat::Dicom, |m| {
        m.pixel_spacing_mm = Some([0.2, 0.3]);
        m.source_to_detector_mm = Some(1020.0);
        m.source_to_patient_mm = Some(765.5);
        m.positioner_angles_deg = Some([-31.5, 12.25]);
        m.photometric = Some(Photometric::Monochrome1);
        m.intensity_relationship = Some(IntensityRelationship::Lin);
        m.intensity_sign = Some(-1);
        m.bits_stored = Some(12);
        m.rescale = Some((2.0, -100.0));
    });
    assert_eq!(x.meta, expected);
    // The meta serialises (runs log it) and comes back equal.
    let json = serde_json::to_string(&x.meta).unwrap();
    assert_eq!(serde_json::from_str::<XrayMeta>(&json).unwrap(), expected);

    // The file as dicom-object sees it: spacing rows first, 16-bit DX, no temporary left.
    let obj = dicom_object::open_file(&path).unwrap();
    assert_eq!(obj.element(tags::IMAGER_PIXEL_SPACING).unwrap().to_multi_float64().unwrap(), vec![0.2, 0.3]);
    assert_eq!(obj.element(tags::BITS_ALLOCATED).unwrap().to_int::<u16>().unwrap(), 16);
    assert_eq!(obj.element(tags::PHOTOMETRIC_INTERPRETATION).unwrap().to_str().unwrap().trim(), "MONOCHROME1");
    assert_eq!(obj.meta().transfer_syntax(), uids::EXPLICIT_VR_LITTLE_ENDIAN);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
}

#[test]
fn dicom_defaults_clamp_and_round() {
    let dir = tempfile::tempdir().unwrap();
    let img = Image::new(1, 5, vec![-5.0, 0.4, 0.6, 70000.0, 1234.0]).unwrap();
    let path = dir.path().join("d.dcm");
    img.save_dicom(&path, &DicomXrayOptions::default()).unwrap();
    let x = XrayFile::read(&path).unwrap();
    assert_eq!(x.image.data(), &[0.0, 0.0, 1.0, 65535.0, 1234.0]);
    let expected = meta(XrayFormat::Dicom, |m| {
        m.photometric = Some(Photometric::Monochrome2);
        m.bits_stored = Some(16);
    });
    assert_eq!(x.meta, expected);
    // An error leaves nothing behind, not even the temporary file.
    let nan = Image::new(1, 1, vec![f32::NAN]).unwrap();
    assert!(nan.save_dicom(dir.path().join("nan.dcm"), &DicomXrayOptions::default()).is_err());
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    let err = img.save_dicom(dir.path().join("no/such/dir/x.dcm"), &DicomXrayOptions::default()).unwrap_err();
    assert!(matches!(err, ImageError::Io { .. }) && err.to_string().contains("x.dcm"), "{err}");
}

#[test]
fn dicom_built_independently_reads_signed_8_bit_and_other_syntaxes() {
    // Signed 16-bit CT-like values with a rescale, implicit VR.
    let mut e = grey_attributes(1, 3, 16, true);
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from([-2000i16, 0, 3000])));
    e.push(text(tags::RESCALE_INTERCEPT, VR::DS, "-1024"));
    e.push(text(tags::RESCALE_SLOPE, VR::DS, "1"));
    e.push(text(tags::PIXEL_SPACING, VR::DS, "0.7\\0.6"));
    let x = XrayFile::from_bytes(&dicom_file(uids::IMPLICIT_VR_LITTLE_ENDIAN, e)).unwrap();
    assert_eq!(x.image.data(), &[-3024.0, -1024.0, 1976.0]);
    assert_eq!(x.meta.rescale, Some((1.0, -1024.0)));
    // No ImagerPixelSpacing: PixelSpacing, rows first.
    assert_eq!(x.meta.pixel_spacing_mm, Some([0.7, 0.6]));

    // 8-bit, and 12 bits stored of 16 allocated, in the other native syntaxes.
    let mut e = grey_attributes(2, 2, 8, false);
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OB, PrimitiveValue::from(vec![0u8, 200, 17, 255])));
    let x = XrayFile::from_bytes(&dicom_file(EXPLICIT_VR_BIG_ENDIAN, e)).unwrap();
    assert_eq!(x.image.data(), &[0.0, 200.0, 17.0, 255.0]);
    let mut e = grey_attributes(1, 2, 16, false);
    e[5] = us(tags::BITS_STORED, 12);
    e[6] = us(tags::HIGH_BIT, 11);
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from([4095u16, 300])));
    for ts in [EXPLICIT_VR_BIG_ENDIAN, uids::EXPLICIT_VR_LITTLE_ENDIAN] {
        let x = XrayFile::from_bytes(&dicom_file(ts, e.clone())).unwrap();
        assert_eq!(x.image.data(), &[4095.0, 300.0], "{ts}");
        assert_eq!(x.meta.bits_stored, Some(12));
    }
    // Encapsulated Uncompressed: the native bytes in one fragment.
    let mut e = grey_attributes(1, 2, 16, false);
    let fragment: Vec<u8> = [4095u16, 300].iter().flat_map(|v| v.to_le_bytes()).collect();
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OB, PixelFragmentSequence::new(vec![], vec![fragment])));
    let x = XrayFile::from_bytes(&dicom_file(uids::ENCAPSULATED_UNCOMPRESSED_EXPLICIT_VR_LITTLE_ENDIAN, e)).unwrap();
    assert_eq!(x.image.data(), &[4095.0, 300.0]);
}

#[test]
fn truncated_dicom_is_an_error_at_every_length() {
    // Large enough that half the file ends inside the pixel data, as for any real X-ray.
    let img = Image::new(32, 32, (0..1024).map(|v| v as f32).collect()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.dcm");
    img.save_dicom(&path, &full_options().with_rescale(1.0, 0.0)).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let half = write(dir.path(), "half.dcm", &bytes[..bytes.len() / 2]);
    let err = XrayFile::read(&half).unwrap_err();
    assert!(matches!(err, ImageError::Decode { format: XrayFormat::Dicom, .. }), "{err}");
    assert!(err.to_string().contains("half.dcm"), "{err}");
    // Every shorter prefix is an error, never a panic: a decode error when the cut splits an
    // element, a missing element when it falls between two (the parser sees a shorter data
    // set), unknown when it removes the `DICM` magic.
    for len in 0..bytes.len() {
        match XrayFile::from_bytes(&bytes[..len]) {
            Err(ImageError::Decode { .. } | ImageError::MissingElement { .. }) => assert!(len >= 132, "{len}"),
            Err(ImageError::UnknownFormat { .. }) => assert!(len < 132, "{len}"),
            other => panic!("prefix of {len} bytes: {other:?}"),
        }
    }
    assert!(XrayFile::from_bytes(&bytes).is_ok());
}

#[test]
fn dicom_without_pixel_data_names_the_element() {
    let x = dicom_file(uids::EXPLICIT_VR_LITTLE_ENDIAN, grey_attributes(2, 2, 16, false));
    let err = XrayFile::from_bytes(&x).unwrap_err();
    assert!(matches!(err, ImageError::MissingElement { name: "PixelData", tag: (0x7FE0, 0x0010), .. }), "{err}");
    assert!(err.to_string().contains("PixelData (7FE0,0010)"), "{err}");
    // Missing Rows likewise.
    let mut e = grey_attributes(2, 2, 16, false);
    e.remove(2);
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from([1u16, 2, 3, 4])));
    let err = XrayFile::from_bytes(&dicom_file(uids::EXPLICIT_VR_LITTLE_ENDIAN, e)).unwrap_err();
    assert!(matches!(err, ImageError::MissingElement { name: "Rows", tag: (0x0028, 0x0010), .. }), "{err}");
    // Pixel data shorter than Rows x Columns.
    let mut e = grey_attributes(2, 2, 16, false);
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from([1u16, 2])));
    let err = XrayFile::from_bytes(&dicom_file(uids::EXPLICIT_VR_LITTLE_ENDIAN, e)).unwrap_err();
    assert!(matches!(err, ImageError::Decode { .. }) && err.to_string().contains("needs 8"), "{err}");
}

#[test]
fn jpeg_baseline_dicom_names_its_transfer_syntax() {
    let mut e = grey_attributes(2, 2, 8, false);
    let jpeg = vec![0xFFu8, 0xD8, 0xFF, 0xD9];
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OB, PixelFragmentSequence::new(vec![], vec![jpeg])));
    let bytes = dicom_file(uids::JPEG_BASELINE8_BIT, e);
    let err = XrayFile::from_bytes(&bytes).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, ImageError::UnsupportedTransferSyntax { ref uid, ref name, .. }
            if uid == "1.2.840.10008.1.2.4.50" && name == "JPEG Baseline (Process 1)"),
        "{msg}"
    );
    assert!(msg.contains("1.2.840.10008.1.2.4.50") && msg.contains("JPEG Baseline (Process 1)"), "{msg}");
}

#[test]
fn colour_multi_frame_and_bad_values_are_typed_dicom_errors() {
    let pixels = || DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from([1u16, 2, 3, 4]));
    let read = |e| XrayFile::from_bytes(&dicom_file(uids::EXPLICIT_VR_LITTLE_ENDIAN, e));

    let mut e = grey_attributes(2, 2, 16, false);
    e[0] = us(tags::SAMPLES_PER_PIXEL, 3);
    e[1] = text(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "RGB");
    e.push(pixels());
    let err = read(e).unwrap_err();
    assert!(matches!(err, ImageError::Colour { format: XrayFormat::Dicom, .. }), "{err}");
    assert!(err.to_string().contains("SamplesPerPixel 3"), "{err}");

    let mut e = grey_attributes(2, 2, 16, false);
    e.push(text(tags::NUMBER_OF_FRAMES, VR::IS, "2"));
    e.push(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from([1u16, 2, 3, 4, 5, 6, 7, 8])));
    assert!(matches!(read(e), Err(ImageError::MultiFrame { frames: 2, .. })));

    let mut e = grey_attributes(2, 2, 16, false);
    e.push(text(tags::PIXEL_INTENSITY_RELATIONSHIP, VR::CS, "SQRT"));
    e.push(pixels());
    let err = read(e).unwrap_err();
    assert!(matches!(err, ImageError::InvalidElement { name: "PixelIntensityRelationship", .. }), "{err}");

    let mut e = grey_attributes(2, 2, 16, false);
    e[5] = us(tags::BITS_STORED, 0);
    e.push(pixels());
    let err = read(e).unwrap_err();
    assert!(matches!(err, ImageError::InvalidElement { name: "BitsStored", .. }), "{err}");

    let mut e = grey_attributes(2, 2, 16, false);
    e.push(text(tags::DISTANCE_SOURCE_TO_DETECTOR, VR::DS, "-3"));
    e.push(pixels());
    let err = read(e).unwrap_err();
    assert!(matches!(err, ImageError::InvalidElement { name: "DistanceSourceToDetector", .. }), "{err}");

    let mut e = grey_attributes(2, 2, 16, false);
    e[4] = us(tags::BITS_ALLOCATED, 32);
    e.push(pixels());
    assert!(matches!(read(e), Err(ImageError::UnsupportedPixelType { .. })));
}

/// Deterministic byte flips (a xorshift, no dependency): decoding may fail but never panic.
#[test]
fn mutated_files_never_panic() {
    let img = Image::new(8, 8, (0..64).map(|v| (v * 97 % 4096) as f32).collect()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let dcm = dir.path().join("m.dcm");
    img.save_dicom(&dcm, &full_options().with_rescale(1.0, 0.0)).unwrap();
    let png = dir.path().join("m.png");
    img.save_png(&png, &PngOptions::default().with_sixteen_bit(true)).unwrap();
    let npy = npy_bytes(&[8, 8], img.data(), npyz::Order::C);
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    };
    for original in [std::fs::read(&dcm).unwrap(), std::fs::read(&png).unwrap(), npy] {
        for _ in 0..2000 {
            let mut bytes = original.clone();
            for _ in 0..1 + next() % 4 {
                // Keep the magic so the format's own decoder is exercised.
                let at = 132 % bytes.len() + (next() as usize) % (bytes.len() - 132 % bytes.len());
                bytes[at] = next() as u8;
            }
            let _ = XrayFile::from_bytes(&bytes);
        }
    }
}

/// A real CT slice of the Visible Human (female), 512 x 512, stored with RescaleIntercept
/// -1024: values come out in Hounsfield units. Run with
/// `cargo test -p rayemb-image --test read -- --ignored` where `../shared/data/dicom-vhf`
/// exists (beside the repository).
#[test]
#[ignore = "needs ../shared/data/dicom-vhf"]
fn reads_a_real_ct_slice_in_hounsfield_units() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/dicom-vhf/vhf.961.dcm");
    let x = XrayFile::read(&path).unwrap();
    assert_eq!((x.image.height(), x.image.width()), (512, 512));
    assert_eq!(x.meta.format, XrayFormat::Dicom);
    assert_eq!(x.meta.rescale.map(|r| r.1), Some(-1024.0));
    assert_eq!(x.image.min(), -1024.0);
    assert!(x.image.max() > 1000.0, "bone should exceed 1000 HU, max {}", x.image.max());
    // Every pixel is the stored sample, read here straight from the element, rescaled.
    let obj = dicom_object::open_file(&path).unwrap();
    let raw = obj.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap();
    let signed = obj.element(tags::PIXEL_REPRESENTATION).unwrap().to_int::<u16>().unwrap() == 1;
    let slope = obj.element(tags::RESCALE_SLOPE).unwrap().to_float64().unwrap();
    let intercept = obj.element(tags::RESCALE_INTERCEPT).unwrap().to_float64().unwrap();
    for (i, pair) in raw.chunks_exact(2).take(512 * 512).enumerate() {
        let stored = if signed {
            f64::from(i16::from_le_bytes([pair[0], pair[1]]))
        } else {
            f64::from(u16::from_le_bytes([pair[0], pair[1]]))
        };
        assert_eq!(f64::from(x.image.data()[i]), slope * stored + intercept, "pixel {i}");
    }
}

/// The resident set of this process (bytes), from /proc (Linux); `None` elsewhere.
fn resident_bytes() -> Option<u64> {
    let statm = std::fs::read_to_string("/proc/self/statm").ok()?;
    Some(statm.split_whitespace().nth(1)?.parse::<u64>().ok()? * 4096)
}

/// `tiff` (little-endian, as the image crate writes it) with its ImageWidth and ImageLength
/// tags set to `side`, the strips left as they are (which the decoder finds inconsistent).
fn tiff_claiming(tiff: &[u8], side: u32) -> Vec<u8> {
    tiff_with(tiff, &[(256, side), (257, side)])
}

/// `tiff` (little-endian) with the values of the tags given set, as LONGs.
fn tiff_with(tiff: &[u8], values: &[(u16, u32)]) -> Vec<u8> {
    let mut out = tiff.to_vec();
    let u16_at = |b: &[u8], at: usize| u16::from_le_bytes([b[at], b[at + 1]]);
    let ifd = u32::from_le_bytes(out[4..8].try_into().unwrap()) as usize;
    for e in 0..usize::from(u16_at(&out, ifd)) {
        let at = ifd + 2 + 12 * e;
        if let Some(&(_, value)) = values.iter().find(|(tag, _)| *tag == u16_at(&out, at)) {
            // The value as a LONG, whatever type it had.
            out[at + 2..at + 4].copy_from_slice(&4u16.to_le_bytes());
            out[at + 8..at + 12].copy_from_slice(&value.to_le_bytes());
        }
    }
    out
}

#[test]
fn tiff_that_is_cut_short_or_claims_a_huge_image_is_an_error_within_bounded_memory() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.tif");
    let raw: Vec<u16> = (0..64 * 64).map(|v| (v * 37 % 65536) as u16).collect();
    let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(64, 64, raw).unwrap();
    write_image(&path, img.into(), image::ImageFormat::Tiff);
    let good = std::fs::read(&path).unwrap();
    assert!(XrayFile::from_bytes(&good).is_ok());
    // Cut at every 97th length: a typed error, never a panic.
    for len in (8..good.len()).step_by(97) {
        let err = XrayFile::from_bytes(&good[..len]).unwrap_err();
        assert!(matches!(err, ImageError::Decode { format: XrayFormat::Tiff, .. }), "{len} bytes: {err}");
    }
    // 2^20 x 2^20 pixels (a terabyte of 16-bit samples) claimed by an 8 kB file.
    let before = resident_bytes();
    let err = XrayFile::from_bytes(&tiff_claiming(&good, 1 << 20)).unwrap_err();
    assert!(matches!(err, ImageError::Decode { format: XrayFormat::Tiff, .. }), "{err}");
    if let (Some(a), Some(b)) = (before, resident_bytes()) {
        assert!(b < a + (256 << 20), "reading it took {} MiB", b.saturating_sub(a) >> 20);
    }
    // Random byte flips past the header: any result, never a panic.
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    for _ in 0..2000 {
        let mut bytes = good.clone();
        for _ in 0..1 + state % 4 {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            let at = 8 + (state as usize) % (bytes.len() - 8);
            bytes[at] = (state >> 32) as u8;
        }
        let _ = XrayFile::from_bytes(&bytes);
    }
}

/// The CRC-32 of PNG chunks (ISO 3309, as PNG's specification gives it).
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

/// `png` with the width and height of its IHDR chunk (the first, at byte 8) set, its CRC redone.
fn png_claiming(png: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = png.to_vec();
    assert_eq!(&out[12..16], b"IHDR");
    out[16..20].copy_from_slice(&width.to_be_bytes());
    out[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32(&out[12..29]);
    out[29..33].copy_from_slice(&crc.to_be_bytes());
    out
}

#[test]
fn images_claiming_more_pixels_than_the_limit_are_refused_from_the_header() {
    let too_large = |err: &ImageError, format: XrayFormat| {
        matches!(err, ImageError::TooLarge { format: f, limit, .. } if *f == format && *limit == rayemb_image::MAX_PIXELS)
            && err.to_string().contains("MAX_PIXELS")
    };
    // TooLarge comes from the header alone; decoding would fail otherwise (or, for the PNGs,
    // hit the `image` crate's 512 MiB limit).
    // PNG: 2^20 x 2^20 (a terabyte) and 9000 x 9000 (just over the limit) claimed by a small
    // file; the same file claiming 64 x 64 still reads.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a.png");
    write_image(&path, image::GrayImage::from_pixel(64, 64, image::Luma([9])).into(), image::ImageFormat::Png);
    let png = std::fs::read(&path).unwrap();
    for (w, h) in [(1 << 20, 1 << 20), (9000, 9000), (1 << 27, 1)] {
        let err = XrayFile::from_bytes(&png_claiming(&png, w, h)).unwrap_err();
        assert!(too_large(&err, XrayFormat::Png), "{w} x {h}: {err}");
        assert!(err.to_string().contains(&format!("{h} x {w} pixels")), "{err}");
    }
    assert_eq!(XrayFile::from_bytes(&png_claiming(&png, 64, 64)).unwrap().image.data()[0], 9.0);
    // TIFF: 2^20 x 2^20 in one strip (RowsPerStrip, tag 278, set to match, so that the strips
    // are consistent with the size and only the limit refuses it).
    let tif = dir.path().join("a.tif");
    write_image(&tif, image::GrayImage::from_pixel(64, 64, image::Luma([9])).into(), image::ImageFormat::Tiff);
    let side = 1 << 20;
    let claim = tiff_with(&std::fs::read(&tif).unwrap(), &[(256, side), (257, side), (278, side)]);
    let err = XrayFile::from_bytes(&claim).unwrap_err();
    assert!(too_large(&err, XrayFormat::Tiff), "{err}");
    // npy: 100000 x 100000 u16 values claimed by a header and 8 bytes.
    let mut header = "{'descr': '<u2', 'fortran_order': False, 'shape': (100000, 100000), }".to_string();
    while !(10 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut npy = b"\x93NUMPY\x01\x00".to_vec();
    npy.extend_from_slice(&u16::try_from(header.len()).unwrap().to_le_bytes());
    npy.extend_from_slice(header.as_bytes());
    npy.extend_from_slice(&[0; 8]);
    let err = XrayFile::from_bytes(&npy).unwrap_err();
    assert!(too_large(&err, XrayFormat::Npy), "{err}");
    // DICOM: Rows = Columns = 65535 (4.3 billion pixels) with 8 bytes of pixel data.
    let mut elements = grey_attributes(65535, 65535, 16, false);
    elements.push(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(vec![0u16; 4].into())));
    let err = XrayFile::from_bytes(&dicom_file(uids::EXPLICIT_VR_LITTLE_ENDIAN, elements)).unwrap_err();
    assert!(too_large(&err, XrayFormat::Dicom), "{err}");
    assert!(err.to_string().contains("65535 x 65535"), "{err}");
}

#[test]
fn a_file_larger_than_the_limit_is_refused_before_it_is_read() {
    // A sparse file: it claims a gigabyte of disk without taking one.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("huge.dcm");
    let file = std::fs::File::create(&path).unwrap();
    file.set_len(rayemb_image::MAX_XRAY_FILE_BYTES + 1).unwrap();
    // FileTooLarge comes from the size alone: a reader that read it would fail to decode it.
    let err = XrayFile::read(&path).unwrap_err();
    assert!(matches!(err, ImageError::FileTooLarge { bytes, limit, .. } if bytes == limit + 1), "{err}");
    assert!(err.to_string().contains("huge.dcm"), "{err}");
}
