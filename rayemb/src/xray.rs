//! An X-ray as a C-arm delivers it: pixels of any size, what they mean (the intensity model)
//! and which of them saw the patient (the field of view), and the working image registration
//! turns it into.

use crate::error::RayembError;
use crate::geom::Detector;
use crate::image::{FieldOfView, Image, IntensityModel, OutsideFov, detect_fov};

/// One intra-operative X-ray: its pixels as they come (row 0 at the top, any size), the
/// [`IntensityModel`] that says how they relate to attenuation, and its [`FieldOfView`].
/// [`Registration::register_xray`](crate::Registration::register_xray) takes it.
///
/// ```
/// use rayemb::image::{FieldOfView, Image, IntensityModel};
/// use rayemb::Xray;
/// let image = Image::new(512, 512, vec![1000.0; 512 * 512])?;
/// let xray = Xray::new(image)
///     .with_intensity(IntensityModel::Raw { air_level: None })
///     .with_fov(FieldOfView::circle(256.0, 256.0, 240.0));
/// assert_eq!(xray.image().width(), 512);
/// # Ok::<(), rayemb::image::ImageError>(())
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Xray {
    image: Image,
    intensity: IntensityModel,
    fov: FieldOfView,
}

impl Xray {
    /// An X-ray of line integrals with nothing collimated (change with the setters).
    pub fn new(image: Image) -> Self {
        Self { image, intensity: IntensityModel::LineIntegral, fov: FieldOfView::full() }
    }

    /// Sets the intensity model (default [`IntensityModel::LineIntegral`]).
    pub fn with_intensity(mut self, intensity: IntensityModel) -> Self {
        self.intensity = intensity;
        self
    }

    /// Sets the field of view (default the whole image).
    pub fn with_fov(mut self, fov: FieldOfView) -> Self {
        self.fov = fov;
        self
    }

    /// Adds the field of view found in the pixels ([`detect_fov`]): an image intensifier's
    /// circle (where none is set), collimator blades and saturated or clipped plateaus, none of
    /// which the CT can explain, so that neither landmarks nor the refinement's similarity are
    /// taken there. What was set already stays: the result is the intersection.
    ///
    /// Errors: those of converting the image with its intensity model.
    ///
    /// ```
    /// use rayemb::image::{Image, IntensityModel};
    /// use rayemb::Xray;
    /// // A raw image saturated (4095) on its left third.
    /// let data = (0..64 * 64).map(|i| if i % 64 < 20 { 4095.0 } else { 900.0 + (i % 13) as f32 }).collect();
    /// let xray = Xray::new(Image::new(64, 64, data)?).with_intensity(IntensityModel::Raw { air_level: None });
    /// let found = xray.with_detected_fov()?;
    /// let w = found.fov().weights(64, 64)?;
    /// assert_eq!((w.get(10, 5), w.get(10, 40)), (0.0, 1.0));
    /// # Ok::<(), rayemb::RayembError>(())
    /// ```
    pub fn with_detected_fov(mut self) -> Result<Self, RayembError> {
        let (h, w) = (self.image.height(), self.image.width());
        let given = if self.fov.is_full() { None } else { Some(self.fov.weights(h, w)?) };
        let lines = self.intensity.to_line_integrals(&self.image, given.as_ref())?;
        let (found, mask) = detect_fov(&self.image, &lines)?;
        if self.fov.circle.is_none() {
            self.fov.circle = found.circle;
        }
        if let Some(mask) = mask {
            self.fov.mask = Some(match self.fov.mask.take() {
                None => mask,
                Some(old) => {
                    let data = old.data().iter().zip(mask.data()).map(|(a, b)| a * b).collect();
                    Image::new(h, w, data)?
                }
            });
        }
        Ok(self)
    }

    /// The pixels as given.
    pub fn image(&self) -> &Image {
        &self.image
    }

    /// The intensity model.
    pub fn intensity(&self) -> IntensityModel {
        self.intensity
    }

    /// The field of view.
    pub fn fov(&self) -> &FieldOfView {
        &self.fov
    }
}

/// The size of the working image of an X-ray of `height` x `width` pixels: its long side
/// `working_size`, the aspect ratio kept, never larger than the X-ray (enlarging adds nothing).
///
/// ```
/// use rayemb::xray::working_dims;
/// assert_eq!(working_dims(1536, 1536, 256), (256, 256));
/// assert_eq!(working_dims(1000, 1500, 256), (171, 256));
/// assert_eq!(working_dims(128, 128, 256), (128, 128));
/// ```
pub fn working_dims(height: usize, width: usize, working_size: usize) -> (usize, usize) {
    let long = height.max(width);
    if long <= working_size {
        return (height, width);
    }
    let s = working_size as f64 / long as f64;
    let scale = |n: usize| ((n as f64 * s).round() as usize).max(1);
    (scale(height), scale(width))
}

/// An X-ray brought to the working resolution, what landmarks, PnP and refinement see
/// ([`Registration::working_xray`](crate::Registration::working_xray)).
#[derive(Debug, Clone)]
pub struct WorkingXray {
    /// Line integrals at the working resolution; pixels outside the field of view are filled
    /// with the lowest value inside (air where air is in view).
    pub image: Image,
    /// The field of view's weights at the working resolution (`None`: all inside).
    pub fov: Option<Image>,
    /// The detector at the working resolution.
    pub detector: Detector,
}

impl WorkingXray {
    /// Converts `xray` (taken with `detector`) to line integrals at the working size (the long
    /// side `working_size` px, see [`working_dims`]).
    pub fn new(xray: &Xray, detector: &Detector, working_size: usize) -> Result<Self, RayembError> {
        let image = xray.image();
        let (h, w) = (detector.height(), detector.width());
        if image.height() != h || image.width() != w {
            return Err(RayembError::XraySize { expected: [h, w], got: [image.height(), image.width()] });
        }
        let fov = if xray.fov().is_full() { None } else { Some(xray.fov().weights(h, w)?) };
        // The conversion checks that every pixel is finite.
        let mut lines = xray.intensity().to_line_integrals(image, fov.as_ref())?;
        if let Some(f) = &fov {
            // Outside the field of view the image is made flat at the lowest value inside, which
            // leaves its normalised range unchanged; `encoder_image` fills it otherwise for an
            // encoder trained so.
            OutsideFov::Lowest.fill(&mut lines, f)?;
        }
        let (wh, ww) = working_dims(h, w, working_size);
        let working = detector.rescaled(wh, ww)?;
        let image = lines.resampled(wh, ww)?;
        let fov = match fov {
            Some(f) => Some(f.resampled(wh, ww)?),
            None => None,
        };
        Ok(Self { image, fov, detector: working })
    }

    /// The factors `(x, y)` that take a point of the working image's pixel frame to the pixel
    /// frame of `given`, the detector of the X-ray as given: its size over the working size.
    ///
    /// ```
    /// use rayemb::geom::Detector;
    /// use rayemb::image::Image;
    /// use rayemb::xray::{WorkingXray, Xray};
    /// let given = Detector::new(512, 384, 1020.0, 0.6, 0.6)?;
    /// let xray = Xray::new(Image::new(512, 384, (0..512 * 384).map(|i| (i % 97) as f32).collect())?);
    /// let working = WorkingXray::new(&xray, &given, 256)?;
    /// assert_eq!(working.scale_to(&given), (2.0, 2.0));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn scale_to(&self, given: &Detector) -> (f64, f64) {
        (given.width() as f64 / self.detector.width() as f64, given.height() as f64 / self.detector.height() as f64)
    }

    /// The working image as an encoder trained with `outside` expects it
    /// ([`EncoderConfig::outside_fov`](crate::embed::EncoderConfig::outside_fov)): the pixels
    /// outside the field of view filled that way. [`image`](Self::image) itself keeps the flat
    /// fill, which is what the refinement and the checks compare inside the field of view; with
    /// [`OutsideFov::Lowest`], or no field of view, the two are the same image.
    ///
    /// ```
    /// use rayemb::geom::Detector;
    /// use rayemb::image::{FieldOfView, Image, OutsideFov};
    /// use rayemb::xray::{WorkingXray, Xray};
    /// let det = Detector::new(64, 64, 1020.0, 1.0, 1.0)?;
    /// let ramp = Image::new(64, 64, (0..64 * 64).map(|i| (i % 64) as f32).collect())?;
    /// let xray = Xray::new(ramp).with_fov(FieldOfView::circle(32.0, 32.0, 20.0));
    /// let w = WorkingXray::new(&xray, &det, 64)?;
    /// let seen = w.encoder_image(OutsideFov::Nearest)?;
    /// // Left of the circle the ramp's low end, right of it its high end; flat in `image`.
    /// assert!(seen.get(32, 2) < seen.get(32, 61) && w.image.get(32, 2) == w.image.get(32, 61));
    /// # Ok::<(), Box<dyn std::error::Error>>(())
    /// ```
    pub fn encoder_image(&self, outside: OutsideFov) -> Result<std::borrow::Cow<'_, Image>, RayembError> {
        match (&self.fov, outside) {
            (Some(f), OutsideFov::Nearest) => {
                let mut image = self.image.clone();
                outside.fill(&mut image, f)?;
                Ok(std::borrow::Cow::Owned(image))
            }
            _ => Ok(std::borrow::Cow::Borrowed(&self.image)),
        }
    }

    /// Whether the point `(u, v)` (pixel frame of the working image) is inside the field of
    /// view.
    pub fn sees(&self, u: f64, v: f64) -> bool {
        let Some(f) = &self.fov else { return true };
        if !(u >= 0.0 && v >= 0.0) {
            return false;
        }
        let (c, r) = (u as usize, v as usize);
        r < f.height() && c < f.width() && f.get(r, c) >= 0.5
    }
}
