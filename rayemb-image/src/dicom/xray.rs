//! Single-frame greyscale X-rays with their acquisition attributes.

use std::path::Path;

use dicom_dictionary_std::tags;
use dicom_pixeldata::PixelDecoder;

use super::DicomFile;
use super::attr::*;
use super::error_chain;
use crate::error::ImageError;
use crate::image::Image;
use crate::xray_file::{IntensityRelationship, Photometric, XrayFile, XrayFormat, XrayMeta};

/// Reads a DICOM Part 10 file (`bytes` from its first byte, preamble included).
pub(crate) fn read_dicom(bytes: &[u8], path: &Path) -> Result<XrayFile, ImageError> {
    let a = DicomFile::from_bytes(bytes, path)?;
    a.check_transfer_syntax()?;

    if let Some(e) = a.get(NUMBER_OF_FRAMES) {
        match e.to_int::<i64>() {
            Ok(1) => {}
            Ok(n) if n > 1 => {
                return Err(ImageError::MultiFrame {
                    path: path.to_path_buf(),
                    frames: u32::try_from(n).unwrap_or(u32::MAX),
                });
            }
            Ok(_) => return Err(a.invalid(NUMBER_OF_FRAMES, "must be at least 1")),
            Err(err) => return Err(a.invalid(NUMBER_OF_FRAMES, err.to_string())),
        }
    }

    let photometric_text = a.required_text(PHOTOMETRIC)?;
    let samples = a.required_u16(SAMPLES_PER_PIXEL)?;
    let colour = |detail: String| ImageError::Colour { path: path.to_path_buf(), format: XrayFormat::Dicom, detail };
    if samples != 1 {
        return Err(colour(format!("SamplesPerPixel {samples}, PhotometricInterpretation {photometric_text}")));
    }
    let photometric = match photometric_text.as_str() {
        "MONOCHROME1" => Photometric::Monochrome1,
        "MONOCHROME2" => Photometric::Monochrome2,
        "PALETTE COLOR" | "RGB" | "ARGB" | "CMYK" | "HSV" | "YBR_FULL" | "YBR_FULL_422" | "YBR_PARTIAL_420"
        | "YBR_PARTIAL_422" | "YBR_ICT" | "YBR_RCT" => {
            return Err(colour(format!("PhotometricInterpretation {photometric_text}")));
        }
        _ => return Err(a.invalid(PHOTOMETRIC, "expected MONOCHROME1 or MONOCHROME2")),
    };

    let (rows, cols) = (a.required_u16(ROWS)?, a.required_u16(COLUMNS)?);
    for (attr, v) in [(ROWS, rows), (COLUMNS, cols)] {
        if v == 0 {
            return Err(a.invalid(attr, "an image needs at least one row and one column"));
        }
    }
    a.check_pixel_count(u32::from(rows), u32::from(cols))?;
    let unsupported_pixels = |pixel_type: String| ImageError::UnsupportedPixelType {
        path: path.to_path_buf(),
        format: XrayFormat::Dicom,
        pixel_type,
    };
    let bits_allocated = a.required_u16(BITS_ALLOCATED)?;
    if bits_allocated != 8 && bits_allocated != 16 {
        return Err(unsupported_pixels(format!("BitsAllocated {bits_allocated} (only 8 and 16 are read)")));
    }
    let bits_stored = a.required_u16(BITS_STORED)?;
    if bits_stored == 0 || bits_stored > bits_allocated {
        return Err(a.invalid(BITS_STORED, format!("must be 1 to BitsAllocated ({bits_allocated})")));
    }
    let high_bit = a.required_u16(HIGH_BIT)?;
    if u32::from(high_bit) + 1 != u32::from(bits_stored) {
        return Err(unsupported_pixels(format!(
            "HighBit {high_bit} with BitsStored {bits_stored} (only HighBit = BitsStored - 1 is read)"
        )));
    }
    let representation = a.required_u16(PIXEL_REPRESENTATION)?;
    if representation > 1 {
        return Err(a.invalid(PIXEL_REPRESENTATION, "must be 0 (unsigned) or 1 (two's complement)"));
    }

    let obj = a.object();
    let Some(pixel_data) = obj.get(tags::PIXEL_DATA) else {
        if obj.get(tags::FLOAT_PIXEL_DATA).is_some() || obj.get(tags::DOUBLE_FLOAT_PIXEL_DATA).is_some() {
            return Err(unsupported_pixels("FloatPixelData or DoubleFloatPixelData (parametric maps)".into()));
        }
        return Err(a.missing(PIXEL_DATA));
    };
    a.check_pixel_data_holds(pixel_data, u32::from(rows), u32::from(cols), bits_allocated)?;

    // Rescale as read at the top level, where X-ray and CT files keep it; missing halves take
    // the defaults dicom-pixeldata applies (slope 1, intercept 0).
    let (slope, intercept) = (a.finite(RESCALE_SLOPE)?, a.finite(RESCALE_INTERCEPT)?);
    let decoded = obj.decode_pixel_data().map_err(|e| a.decode_error(error_chain(&e)))?;
    let data: Vec<f32> = decoded.to_vec().map_err(|e| a.decode_error(error_chain(&e)))?;
    let rescale = match (slope, intercept) {
        (None, None) => {
            // Enhanced objects keep it in functional groups, which dicom-pixeldata applies too.
            let applied = decoded.rescale().ok().and_then(|r| r.first().copied());
            applied.filter(|r| r.slope != 1.0 || r.intercept != 0.0).map(|r| (r.slope, r.intercept))
        }
        (s, i) => Some((s.unwrap_or(1.0), i.unwrap_or(0.0))),
    };
    let image = Image::new(usize::from(rows), usize::from(cols), data).map_err(|e| a.decode_error(e.to_string()))?;

    let intensity_relationship = match a.text(INTENSITY_RELATIONSHIP).as_deref() {
        None => None,
        Some("LIN") => Some(IntensityRelationship::Lin),
        Some("LOG") => Some(IntensityRelationship::Log),
        Some("DISP") => Some(IntensityRelationship::Disp),
        Some(_) => return Err(a.invalid(INTENSITY_RELATIONSHIP, "expected LIN, LOG or DISP")),
    };
    let intensity_sign = match a.get(INTENSITY_SIGN) {
        None => None,
        Some(e) => match e.to_int::<i32>() {
            Ok(1) => Some(1),
            Ok(-1) => Some(-1),
            _ => return Err(a.invalid(INTENSITY_SIGN, "expected +1 or -1")),
        },
    };
    let pixel_spacing_mm = match a.spacing_mm(IMAGER_PIXEL_SPACING)? {
        Some(s) => Some(s),
        None => a.spacing_mm(PIXEL_SPACING)?,
    };
    let meta = XrayMeta {
        pixel_spacing_mm,
        source_to_detector_mm: a.length_mm(SOURCE_TO_DETECTOR)?,
        source_to_patient_mm: a.length_mm(SOURCE_TO_PATIENT)?,
        positioner_angles_deg: match (a.angle_deg(POSITIONER_PRIMARY_ANGLE)?, a.angle_deg(POSITIONER_SECONDARY_ANGLE)?)
        {
            (Some(primary), Some(secondary)) => Some([primary, secondary]),
            (Some(primary), None) => Some([primary, 0.0]),
            _ => None,
        },
        photometric: Some(photometric),
        intensity_relationship,
        intensity_sign,
        bits_stored: Some(bits_stored),
        rescale,
        ..XrayMeta::new(XrayFormat::Dicom)
    };
    Ok(XrayFile { image, meta })
}
