//! A small writer of 16-bit Digital X-Ray files, for tests and examples (feature `dicom-write`).

use std::hash::{Hash, Hasher};
use std::path::Path;

use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::{tags, uids};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use serde::{Deserialize, Serialize};

use super::attr::*;
use super::{Attr, error_chain};
use crate::atomic::write_atomically;
use crate::error::ImageError;
use crate::image::Image;
use crate::xray_file::{IntensityRelationship, Photometric, XrayFormat};

/// Options of [`Image::save_dicom`]. Default: MONOCHROME2, 16 bits stored, no rescale, no
/// geometry and no intensity relationship written.
///
/// ```
/// use rayemb_image::{DicomXrayOptions, IntensityRelationship};
/// let o = DicomXrayOptions::default()
///     .with_pixel_spacing_mm([0.3, 0.3])
///     .with_source_to_detector_mm(1020.0)
///     .with_intensity_relationship(IntensityRelationship::Lin, 1);
/// assert_eq!(o.bits_stored, 16);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DicomXrayOptions {
    /// Photometric Interpretation written. It only labels the values, which are written as
    /// given: for [`Photometric::Monochrome1`] pass values that are low where bright. Default
    /// [`Photometric::Monochrome2`].
    pub photometric: Photometric,
    /// Bits Stored, 1 to 16; stored values are clamped to `2^bits_stored - 1`. Default `16`.
    pub bits_stored: u16,
    /// Imager Pixel Spacing `[row, column]` in mm. Default `None` (not written).
    pub pixel_spacing_mm: Option<[f64; 2]>,
    /// Distance Source to Detector in mm. Default `None`.
    pub source_to_detector_mm: Option<f64>,
    /// Distance Source to Patient in mm. Default `None`.
    pub source_to_patient_mm: Option<f64>,
    /// Positioner Primary and Secondary Angle `[primary, secondary]` in degrees (LAO and
    /// cranial positive), in `[-180, 180]`. Default `None`.
    #[serde(default)]
    pub positioner_angles_deg: Option<[f64; 2]>,
    /// Pixel Intensity Relationship and its sign (`+1` or `-1`). Default `None`.
    pub intensity_relationship: Option<(IntensityRelationship, i8)>,
    /// Rescale `(slope, intercept)`: pixel values `v` are stored as `round((v - intercept) /
    /// slope)`, so that a reader applying the rescale gets `v` back up to the rounding.
    /// Default `None` (values stored as they are, no rescale written).
    pub rescale: Option<(f64, f64)>,
}

impl Default for DicomXrayOptions {
    fn default() -> Self {
        DicomXrayOptions {
            photometric: Photometric::Monochrome2,
            bits_stored: 16,
            pixel_spacing_mm: None,
            source_to_detector_mm: None,
            source_to_patient_mm: None,
            positioner_angles_deg: None,
            intensity_relationship: None,
            rescale: None,
        }
    }
}

impl DicomXrayOptions {
    /// Sets [`photometric`](Self::photometric) (default [`Photometric::Monochrome2`]).
    pub fn with_photometric(mut self, photometric: Photometric) -> Self {
        self.photometric = photometric;
        self
    }

    /// Sets [`bits_stored`](Self::bits_stored) (default `16`).
    pub fn with_bits_stored(mut self, bits_stored: u16) -> Self {
        self.bits_stored = bits_stored;
        self
    }

    /// Sets [`pixel_spacing_mm`](Self::pixel_spacing_mm) (default `None`).
    pub fn with_pixel_spacing_mm(mut self, spacing: [f64; 2]) -> Self {
        self.pixel_spacing_mm = Some(spacing);
        self
    }

    /// Sets [`source_to_detector_mm`](Self::source_to_detector_mm) (default `None`).
    pub fn with_source_to_detector_mm(mut self, distance: f64) -> Self {
        self.source_to_detector_mm = Some(distance);
        self
    }

    /// Sets [`source_to_patient_mm`](Self::source_to_patient_mm) (default `None`).
    pub fn with_source_to_patient_mm(mut self, distance: f64) -> Self {
        self.source_to_patient_mm = Some(distance);
        self
    }

    /// Sets [`positioner_angles_deg`](Self::positioner_angles_deg) (default `None`).
    pub fn with_positioner_angles_deg(mut self, primary: f64, secondary: f64) -> Self {
        self.positioner_angles_deg = Some([primary, secondary]);
        self
    }

    /// Sets [`intensity_relationship`](Self::intensity_relationship) (default `None`).
    pub fn with_intensity_relationship(mut self, relationship: IntensityRelationship, sign: i8) -> Self {
        self.intensity_relationship = Some((relationship, sign));
        self
    }

    /// Sets [`rescale`](Self::rescale) (default `None`).
    pub fn with_rescale(mut self, slope: f64, intercept: f64) -> Self {
        self.rescale = Some((slope, intercept));
        self
    }

    fn validate(&self) -> Result<(), ImageError> {
        let bad = |what, reason: String| Err(ImageError::InvalidParameter { what, reason });
        if !(1..=16).contains(&self.bits_stored) {
            return bad("DICOM bits stored", format!("{} (must be 1 to 16)", self.bits_stored));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if let Some(s) = self.pixel_spacing_mm.filter(|s| !s.iter().all(|&v| positive(v))) {
            return bad("DICOM pixel spacing", format!("{s:?} mm (must be positive)"));
        }
        for (what, d) in [
            ("DICOM source to detector distance", self.source_to_detector_mm),
            ("DICOM source to patient distance", self.source_to_patient_mm),
        ] {
            if let Some(d) = d.filter(|&d| !positive(d)) {
                return bad(what, format!("{d} mm (must be positive)"));
            }
        }
        if let Some(a) = self.positioner_angles_deg.filter(|a| !a.iter().all(|v| (-180.0..=180.0).contains(v))) {
            return bad("DICOM positioner angles", format!("{a:?} degrees (must lie in [-180, 180])"));
        }
        if let Some((_, sign)) = self.intensity_relationship.filter(|&(_, s)| s != 1 && s != -1) {
            return bad("DICOM intensity relationship sign", format!("{sign} (must be +1 or -1)"));
        }
        let usable = |(slope, intercept): (f64, f64)| slope.is_finite() && slope != 0.0 && intercept.is_finite();
        if let Some((slope, intercept)) = self.rescale.filter(|&r| !usable(r)) {
            return bad("DICOM rescale", format!("slope {slope}, intercept {intercept}"));
        }
        Ok(())
    }
}

/// A decimal string (VR DS) of at most 16 characters, the limit of the standard, as close to
/// `v` as that allows.
fn decimal_string(v: f64) -> String {
    let plain = format!("{v}");
    if plain.len() <= 16 {
        return plain;
    }
    // The closest of the fixed-point and exponent forms that fit: fixed point loses small
    // values, the exponent form some digits of large ones.
    let error = |s: &String| s.parse::<f64>().map_or(f64::INFINITY, |back| (back - v).abs());
    (0..=15)
        .map(|p| format!("{v:.p$}"))
        .chain((0..=15).map(|p| format!("{v:.p$e}")))
        .filter(|s| s.len() <= 16)
        .min_by(|a, b| error(a).total_cmp(&error(b)))
        .unwrap_or(plain)
}

/// A UID under the `2.25` root (UUID-derived), here from a hash of what is written, so that
/// the same image and options give the same file.
fn uid(seed: &impl Hash, part: u8) -> String {
    let mut h = std::collections::hash_map::DefaultHasher::new();
    seed.hash(&mut h);
    part.hash(&mut h);
    format!("2.25.{}", h.finish())
}

impl Image {
    /// Writes the image as a single-frame, 16-bit unsigned, Explicit VR Little Endian DICOM
    /// file of the Digital X-Ray (for presentation) storage class, with Rows/Columns and the
    /// attributes of `options`; meant for tests and examples, it has none of the patient or
    /// study data a clinical file carries. Values are rounded and clamped to the stored range
    /// (after undoing [`rescale`](DicomXrayOptions::rescale)). The file appears complete or not
    /// at all. Non-finite pixels, images wider or taller than 65535 and invalid options are
    /// errors.
    ///
    /// ```
    /// use rayemb_image::{DicomXrayOptions, Image, XrayFile};
    /// let dir = std::env::temp_dir().join("rayemb-doc-dicom");
    /// std::fs::create_dir_all(&dir)?;
    /// let path = dir.join("ramp.dcm");
    /// let img = Image::new(2, 3, vec![0.0, 100.0, 200.0, 300.0, 400.0, 65535.0])?;
    /// img.save_dicom(&path, &DicomXrayOptions::default().with_pixel_spacing_mm([0.2, 0.25]))?;
    /// let back = XrayFile::read(&path)?;
    /// assert_eq!(back.image, img);
    /// assert_eq!(back.meta.pixel_spacing_mm, Some([0.2, 0.25]));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn save_dicom(&self, path: impl AsRef<Path>, options: &DicomXrayOptions) -> Result<(), ImageError> {
        let path = path.as_ref();
        let bytes = self.dicom_bytes(options, path)?;
        write_atomically(path, "DICOM path", |tmp| std::fs::write(tmp, &bytes).map_err(|e| ImageError::io(path, e)))
    }

    /// The DICOM file of [`save_dicom`](Self::save_dicom), in memory; `path` names it in errors.
    fn dicom_bytes(&self, options: &DicomXrayOptions, path: &Path) -> Result<Vec<u8>, ImageError> {
        options.validate()?;
        self.check_finite()?;
        let too_big = || ImageError::InvalidParameter {
            what: "DICOM image size",
            reason: format!("{} x {} (DICOM Rows and Columns are at most 65535)", self.height(), self.width()),
        };
        let rows = u16::try_from(self.height()).map_err(|_| too_big())?;
        let cols = u16::try_from(self.width()).map_err(|_| too_big())?;
        let max = f64::from((1u32 << options.bits_stored) - 1);
        let (slope, intercept) = options.rescale.unwrap_or((1.0, 0.0));
        let stored: Vec<u16> =
            self.data().iter().map(|&v| ((f64::from(v) - intercept) / slope).round().clamp(0.0, max) as u16).collect();

        let seed = (&stored, rows, cols, format!("{options:?}"));
        let instance_uid = uid(&seed, 0);
        let sop_class = uids::DIGITAL_X_RAY_IMAGE_STORAGE_FOR_PRESENTATION;
        let text = |a: Attr, vr, value: &str| DataElement::new(a.tag, vr, PrimitiveValue::from(value));
        let us = |a: Attr, value: u16| DataElement::new(a.tag, VR::US, PrimitiveValue::from(value));
        let ds = |a: Attr, values: &[f64]| {
            DataElement::new(a.tag, VR::DS, PrimitiveValue::Strs(values.iter().map(|&v| decimal_string(v)).collect()))
        };
        let mut obj = InMemDicomObject::new_empty();
        obj.put(DataElement::new(tags::SOP_CLASS_UID, VR::UI, PrimitiveValue::from(sop_class)));
        obj.put(DataElement::new(tags::SOP_INSTANCE_UID, VR::UI, PrimitiveValue::from(instance_uid.as_str())));
        obj.put(DataElement::new(tags::MODALITY, VR::CS, PrimitiveValue::from("DX")));
        obj.put(DataElement::new(tags::PRESENTATION_INTENT_TYPE, VR::CS, PrimitiveValue::from("FOR PRESENTATION")));
        obj.put(DataElement::new(tags::STUDY_INSTANCE_UID, VR::UI, PrimitiveValue::from(uid(&seed, 1))));
        obj.put(DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, PrimitiveValue::from(uid(&seed, 2))));
        obj.put(us(SAMPLES_PER_PIXEL, 1));
        obj.put(text(PHOTOMETRIC, VR::CS, options.photometric.as_dicom()));
        obj.put(us(ROWS, rows));
        obj.put(us(COLUMNS, cols));
        obj.put(us(BITS_ALLOCATED, 16));
        obj.put(us(BITS_STORED, options.bits_stored));
        obj.put(us(HIGH_BIT, options.bits_stored - 1));
        obj.put(us(PIXEL_REPRESENTATION, 0));
        if let Some([r, c]) = options.pixel_spacing_mm {
            obj.put(ds(IMAGER_PIXEL_SPACING, &[r, c]));
        }
        if let Some(d) = options.source_to_detector_mm {
            obj.put(ds(SOURCE_TO_DETECTOR, &[d]));
        }
        if let Some(d) = options.source_to_patient_mm {
            obj.put(ds(SOURCE_TO_PATIENT, &[d]));
        }
        if let Some([primary, secondary]) = options.positioner_angles_deg {
            obj.put(ds(POSITIONER_PRIMARY_ANGLE, &[primary]));
            obj.put(ds(POSITIONER_SECONDARY_ANGLE, &[secondary]));
        }
        if let Some((relationship, sign)) = options.intensity_relationship {
            obj.put(text(INTENSITY_RELATIONSHIP, VR::CS, relationship.as_dicom()));
            obj.put(DataElement::new(INTENSITY_SIGN.tag, VR::SS, PrimitiveValue::from(i16::from(sign))));
        }
        if let Some((slope, intercept)) = options.rescale {
            obj.put(ds(RESCALE_INTERCEPT, &[intercept]));
            obj.put(ds(RESCALE_SLOPE, &[slope]));
            // "US": unspecified units, the one RescaleType that claims nothing.
            obj.put(DataElement::new(tags::RESCALE_TYPE, VR::LO, PrimitiveValue::from("US")));
        }
        obj.put(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(stored.into())));

        let encode_error =
            |reason: String| ImageError::Encode { path: path.to_path_buf(), format: XrayFormat::Dicom, reason };
        let file = obj
            .with_meta(
                FileMetaTableBuilder::new()
                    .transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN)
                    .media_storage_sop_class_uid(sop_class)
                    .media_storage_sop_instance_uid(instance_uid),
            )
            .map_err(|e| encode_error(error_chain(&e)))?;
        let mut bytes = Vec::new();
        file.write_all(&mut bytes).map_err(|e| encode_error(error_chain(&e)))?;
        Ok(bytes)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dicom::{check_dicom_lengths, read_dicom};

    #[test]
    fn decimal_strings_fit_sixteen_characters() {
        assert_eq!(decimal_string(0.148), "0.148");
        assert_eq!(decimal_string(1020.0), "1020");
        assert_eq!(decimal_string(-1024.0), "-1024");
        for v in [1.0 / 3.0, -2.0 / 3.0, 123_456.789_012_345_67, 1e300, -1e-300, 6.02214076e23] {
            let s = decimal_string(v);
            assert!(s.len() <= 16, "{v}: {s}");
            let back: f64 = s.parse().unwrap();
            assert!(((back - v) / v).abs() < 1e-9, "{v}: {s}");
        }
    }

    #[test]
    fn overlong_element_lengths_fail_fast() {
        let img = Image::new(4, 4, (0..16).map(|v| v as f32).collect()).unwrap();
        let bytes = img.dicom_bytes(&DicomXrayOptions::default(), Path::new("a.dcm")).unwrap();
        assert_eq!(check_dicom_lengths(&bytes), Ok(()));
        // Modality (0008,0060) CS "DX": its 2-byte length follows the VR.
        let at = bytes.windows(6).position(|w| w == [0x08, 0x00, 0x60, 0x00, b'C', b'S']).unwrap();
        let mut bad = bytes.clone();
        bad[at + 6..at + 8].copy_from_slice(&0xFFF0u16.to_le_bytes());
        let err = check_dicom_lengths(&bad).unwrap_err();
        assert!(err.contains("(0008,0060)") && err.contains("65520"), "{err}");
        // Pixel data (7FE0,0010) OW: a 4-byte length after 2 reserved bytes.
        let at = bytes.windows(6).position(|w| w == [0xE0, 0x7F, 0x10, 0x00, b'O', b'W']).unwrap();
        let mut bad = bytes.clone();
        bad[at + 8..at + 12].copy_from_slice(&0x7FFF_FFF0u32.to_le_bytes());
        let err = read_dicom(&bad, Path::new("p.dcm")).unwrap_err();
        assert!(matches!(err, ImageError::Decode { .. }) && err.to_string().contains("7FE0,0010"), "{err}");
        // The meta group too: the length of the Transfer Syntax UID (0002,0010).
        let at = bytes.windows(6).position(|w| w == [0x02, 0x00, 0x10, 0x00, b'U', b'I']).unwrap();
        let mut bad = bytes.clone();
        bad[at + 6..at + 8].copy_from_slice(&0xFFFFu16.to_le_bytes());
        assert!(check_dicom_lengths(&bad).unwrap_err().contains("(0002,0010)"));
    }

    #[test]
    fn invalid_writer_options_are_errors() {
        let img = Image::new(1, 1, vec![1.0]).unwrap();
        let bad = [
            DicomXrayOptions::default().with_bits_stored(0),
            DicomXrayOptions::default().with_bits_stored(17),
            DicomXrayOptions::default().with_pixel_spacing_mm([0.0, 0.1]),
            DicomXrayOptions::default().with_source_to_detector_mm(f64::NAN),
            DicomXrayOptions::default().with_intensity_relationship(IntensityRelationship::Log, 0),
            DicomXrayOptions::default().with_rescale(0.0, 1.0),
        ];
        for o in bad {
            assert!(
                matches!(img.dicom_bytes(&o, Path::new("o.dcm")), Err(ImageError::InvalidParameter { .. })),
                "{o:?}"
            );
        }
        let nan = Image::new(1, 1, vec![f32::NAN]).unwrap();
        assert!(matches!(
            nan.dicom_bytes(&DicomXrayOptions::default(), Path::new("n.dcm")),
            Err(ImageError::NonFinite { .. })
        ));
        let wide = Image::zeros(1, 65536).unwrap();
        assert!(wide.dicom_bytes(&DicomXrayOptions::default(), Path::new("w.dcm")).is_err());
    }
}
