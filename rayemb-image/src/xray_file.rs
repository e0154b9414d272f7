//! What an X-ray file is and says: its format, its pixels and the acquisition metadata it
//! carries. The readers ([`crate::read`] dispatching to the DICOM, raster and npy decoders)
//! produce these; nothing here reads a file.

use serde::{Deserialize, Serialize};

pub use crate::format::XrayFormat;
use crate::image::Image;

/// DICOM Photometric Interpretation (0028,0004) of a greyscale image: which way the grey
/// scale runs. The readers never invert; this says whether the caller has to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
pub enum Photometric {
    /// `MONOCHROME1`: the lowest value is displayed white, i.e. low values are bright (common
    /// in radiographs from CR and DX systems).
    Monochrome1,
    /// `MONOCHROME2`: the lowest value is displayed black, i.e. high values are bright.
    #[default]
    Monochrome2,
}

impl Photometric {
    /// The DICOM defined term, `"MONOCHROME1"` or `"MONOCHROME2"`.
    pub fn as_dicom(self) -> &'static str {
        match self {
            Photometric::Monochrome1 => "MONOCHROME1",
            Photometric::Monochrome2 => "MONOCHROME2",
        }
    }
}

/// DICOM Pixel Intensity Relationship (0028,1040): how stored values relate to the X-ray
/// beam intensity reaching the detector. Together with the sign (0028,1041) it tells whether
/// an image still has to be log-converted into attenuation line integrals.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum IntensityRelationship {
    /// `LIN`: approximately proportional to the beam intensity (raw, "for processing" data);
    /// line integrals are `-ln(I / I0)`.
    Lin,
    /// `LOG`: logarithmic in the beam intensity, i.e. already proportional to attenuation
    /// (up to sign, offset and scale).
    Log,
    /// `DISP`: processed for display (e.g. a presentation LUT applied); only approximately
    /// related to the physics.
    Disp,
}

impl IntensityRelationship {
    /// The DICOM defined term: `"LIN"`, `"LOG"` or `"DISP"`.
    pub fn as_dicom(self) -> &'static str {
        match self {
            IntensityRelationship::Lin => "LIN",
            IntensityRelationship::Log => "LOG",
            IntensityRelationship::Disp => "DISP",
        }
    }
}

/// What a file says about its image, beyond the pixels. Every field but
/// [`format`](Self::format) is `None` when the file does not say; only DICOM carries more
/// than [`bits_stored`](Self::bits_stored).
///
/// ```
/// use rayemb_image::{XrayFormat, XrayMeta};
/// let meta = XrayMeta::new(XrayFormat::Png);
/// assert_eq!(meta.pixel_spacing_mm, None);
/// assert_eq!(XrayMeta::default().format, XrayFormat::Npy);
/// ```
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[non_exhaustive]
pub struct XrayMeta {
    /// The format the file was read as.
    pub format: XrayFormat,
    /// `[row spacing, column spacing]` in mm, in DICOM order: the distance between the centres
    /// of adjacent rows, then of adjacent columns. From Imager Pixel Spacing (0018,1164), the
    /// spacing in the detector plane, else from Pixel Spacing (0028,0030), which in projection
    /// radiography may be calibrated to the patient (i.e. divided by the magnification).
    pub pixel_spacing_mm: Option<[f64; 2]>,
    /// Distance Source to Detector (0018,1110), in mm: the source-to-image distance (SID).
    pub source_to_detector_mm: Option<f64>,
    /// Distance Source to Patient (0018,1111), in mm: source to the isocentre or the patient's
    /// entrance surface, as the modality defines it.
    pub source_to_patient_mm: Option<f64>,
    /// `[primary, secondary]` in degrees: Positioner Primary Angle (0018,1510), from RAO
    /// (negative) to LAO (positive), and Positioner Secondary Angle (0018,1511), from caudal
    /// (negative) to cranial (positive), the C-arm's angles about the patient. A file with a
    /// primary angle and no secondary one has secondary 0.
    #[serde(default)]
    pub positioner_angles_deg: Option<[f64; 2]>,
    /// Photometric Interpretation (0028,0004): which way the grey scale runs.
    pub photometric: Option<Photometric>,
    /// Pixel Intensity Relationship (0028,1040): raw (`LIN`), logarithmic (`LOG`) or display
    /// (`DISP`) values.
    pub intensity_relationship: Option<IntensityRelationship>,
    /// Pixel Intensity Relationship Sign (0028,1041): `+1` when stored values increase with
    /// the beam intensity, `-1` when they decrease (high values = more attenuation).
    pub intensity_sign: Option<i8>,
    /// The bits used per integer sample: DICOM Bits Stored (0028,0101), which may be fewer
    /// than allocated (a 12-bit detector in 16-bit words); the bit depth of an integer PNG or
    /// TIFF. `None` for float data and for npy arrays.
    pub bits_stored: Option<u16>,
    /// DICOM `(slope, intercept)` from Rescale Slope (0028,1053) and Rescale Intercept
    /// (0028,1052), as read; they have already been applied to the pixels (`value = slope *
    /// stored + intercept`, e.g. Hounsfield units for CT). `None` when the file has none.
    pub rescale: Option<(f64, f64)>,
}

impl XrayMeta {
    /// Metadata that knows only its format.
    pub fn new(format: XrayFormat) -> Self {
        XrayMeta { format, ..XrayMeta::default() }
    }
}

/// An X-ray image read from a file, with what the file says about it.
///
/// Pixels are returned as the file stores them, converted to f32 but neither normalised nor
/// inverted: an 8-bit PNG pixel of 200 reads `200.0`, a 16-bit one of 40000 reads `40000.0`;
/// DICOM pixels have the modality rescale applied (see [`XrayMeta::rescale`]).
#[derive(Debug, Clone, PartialEq)]
pub struct XrayFile {
    /// The pixels, row-major, row 0 at the top (the file's first row).
    pub image: Image,
    /// What the file says about them.
    pub meta: XrayMeta,
}
