//! `rayemb evaluate --figures DIR`: the paper's figures as PNGs, drawn headless: box plots of
//! mTRE per method (Fig. 5), similarity maps of a few points with their true and found
//! projections (Fig. 6 left) and similarity against 2D error (Fig. 6 right).
//!
//! plotters draws into an RGB buffer; its bitmap backend has no text of its own without a
//! system font library, so [`Labelled`] rasterises labels with ab_glyph from the DejaVu Sans
//! shipped in `assets/` (the same pixels on every machine).

use std::path::Path;
use std::sync::OnceLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont};
use nalgebra::Point2;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters_backend::text_anchor::{HPos, VPos};
use plotters_backend::{BackendColor, BackendCoord, BackendTextStyle, DrawingErrorKind};
// `BackendStyle` is named in full: imported, its `stroke_width` would clash with `Color`'s.
use rayemb::image::Image;
use rayemb::landmarks::SimilarityMap;

/// DejaVu Sans (Bitstream Vera licence, `assets/DejaVuSans.LICENSE`).
static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

type FigureResult<T = ()> = Result<T, Box<dyn std::error::Error>>;

fn font() -> FigureResult<&'static FontRef<'static>> {
    static FONT: OnceLock<Option<FontRef<'static>>> = OnceLock::new();
    FONT.get_or_init(|| FontRef::try_from_slice(FONT_BYTES).ok())
        .as_ref()
        .ok_or_else(|| "the shipped font does not parse".into())
}

/// A bitmap backend whose text is drawn by ab_glyph; every other primitive is the bitmap's.
struct Labelled<'a> {
    inner: BitMapBackend<'a>,
    font: &'static FontRef<'static>,
}

impl Labelled<'_> {
    /// Glyphs of `text` laid out on one line at `size` px: (glyph, x of its origin), the line's
    /// width and its ascent and descent.
    fn layout(&self, text: &str, size: f64) -> (Vec<(ab_glyph::Glyph, f32)>, f32, f32, f32) {
        let scaled = self.font.as_scaled(PxScale::from(size as f32));
        let mut caret = 0.0f32;
        let mut last = None;
        let mut glyphs = Vec::with_capacity(text.len());
        for ch in text.chars() {
            let id = scaled.glyph_id(ch);
            if let Some(prev) = last {
                caret += scaled.kern(prev, id);
            }
            glyphs.push((id.with_scale(scaled.scale()), caret));
            caret += scaled.h_advance(id);
            last = Some(id);
        }
        (glyphs, caret, scaled.ascent(), scaled.descent())
    }
}

impl DrawingBackend for Labelled<'_> {
    type ErrorType = <BitMapBackend<'static> as DrawingBackend>::ErrorType;

    fn get_size(&self) -> (u32, u32) {
        self.inner.get_size()
    }
    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.ensure_prepared()
    }
    fn present(&mut self) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.present()
    }
    fn draw_pixel(
        &mut self,
        point: BackendCoord,
        color: BackendColor,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_pixel(point, color)
    }
    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_line(from, to, style)
    }
    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        upper_left: BackendCoord,
        bottom_right: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_rect(upper_left, bottom_right, style, fill)
    }
    fn draw_path<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        path: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_path(path, style)
    }
    fn draw_circle<S: plotters_backend::BackendStyle>(
        &mut self,
        center: BackendCoord,
        radius: u32,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.draw_circle(center, radius, style, fill)
    }
    fn fill_polygon<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.fill_polygon(vert, style)
    }
    fn blit_bitmap(
        &mut self,
        pos: BackendCoord,
        size: (u32, u32),
        src: &[u8],
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        self.inner.blit_bitmap(pos, size, src)
    }

    fn draw_text<TStyle: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &TStyle,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<Self::ErrorType>> {
        let color = style.color();
        if color.alpha == 0.0 {
            return Ok(());
        }
        let (glyphs, width, ascent, descent) = self.layout(text, style.size());
        let height = ascent - descent;
        let dx = match style.anchor().h_pos {
            HPos::Left => 0.0,
            HPos::Right => -width,
            HPos::Center => -width / 2.0,
        };
        let dy = match style.anchor().v_pos {
            VPos::Top => 0.0,
            VPos::Center => -height / 2.0,
            VPos::Bottom => -height,
        };
        let transform = style.transform();
        let (w, h) = self.get_size();
        let mut pixels = Vec::new();
        for (glyph, x) in glyphs {
            let mut glyph = glyph;
            glyph.position = ab_glyph::point(x, ascent);
            if let Some(outline) = self.font.outline_glyph(glyph) {
                let b = outline.px_bounds();
                outline.draw(|gx, gy, coverage| {
                    let (x, y) = ((b.min.x + gx as f32 + dx).round() as i32, (b.min.y + gy as f32 + dy).round() as i32);
                    pixels.push((x, y, coverage));
                });
            }
        }
        for (x, y, coverage) in pixels {
            let (x, y) = transform.transform(x, y);
            let (x, y) = (pos.0 + x, pos.1 + y);
            if coverage > 0.0 && x >= 0 && y >= 0 && x < w as i32 && y < h as i32 {
                let c = BackendColor { alpha: color.alpha * f64::from(coverage.min(1.0)), rgb: color.rgb };
                self.inner.draw_pixel((x, y), c)?;
            }
        }
        Ok(())
    }

    fn estimate_text_size<TStyle: BackendTextStyle>(
        &self,
        text: &str,
        style: &TStyle,
    ) -> Result<(u32, u32), DrawingErrorKind<Self::ErrorType>> {
        let (_, width, ascent, descent) = self.layout(text, style.size());
        Ok((width.ceil() as u32, (ascent - descent).ceil() as u32))
    }
}

/// A white `w x h` canvas; `draw` paints it, then it is written as a PNG, whole or not at all.
fn canvas(
    path: &Path,
    (w, h): (u32, u32),
    draw: impl FnOnce(&DrawingArea<Labelled<'_>, Shift>) -> FigureResult,
) -> FigureResult {
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let backend = Labelled { inner: BitMapBackend::with_buffer(&mut buf, (w, h)), font: font()? };
        let area = backend.into_drawing_area();
        draw(&area)?;
        area.present()?;
    }
    let rgb = image::RgbImage::from_raw(w, h, buf).ok_or("figure buffer of the wrong size")?;
    rayemb::image::write_atomically(path, "figure", |tmp| Ok(rgb.save_with_format(tmp, image::ImageFormat::Png)?))?;
    Ok(())
}

/// The range a log axis shows for `values` (positive, finite), with a little room each side.
fn log_range(values: impl Iterator<Item = f64>, floor: f64) -> (f32, f32) {
    let (lo, hi) = values
        .filter(|v| v.is_finite() && *v > 0.0)
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return (floor as f32, 10.0);
    }
    ((lo.max(floor) / 1.5) as f32, (hi * 1.5).max(lo.max(floor) * 10.0) as f32)
}

/// Tukey's box of `values` on a log axis: the quartiles, and whiskers to the most extreme values
/// within 1.5 inter-quartile ranges of them in log10 (`[low whisker, q1, median, q3, high
/// whisker]`); `None` for no positive values.
fn log_box(values: &[f64]) -> Option<[f64; 5]> {
    let mut logs: Vec<f64> = values.iter().filter(|v| **v > 0.0 && v.is_finite()).map(|v| v.log10()).collect();
    logs.sort_by(f64::total_cmp);
    let q = |p: f64| rayemb::geom::percentile(&logs, p).ok();
    let (q1, q2, q3) = (q(25.0)?, q(50.0)?, q(75.0)?);
    let iqr = q3 - q1;
    let lo = logs.iter().copied().find(|v| *v >= q1 - 1.5 * iqr).unwrap_or(q1);
    let hi = logs.iter().rev().copied().find(|v| *v <= q3 + 1.5 * iqr).unwrap_or(q3);
    Some([lo, q1, q2, q3, hi].map(|v| 10f64.powf(v)))
}

/// Fig. 5: one box per method of its views' mTRE (mm, log axis; Tukey's whiskers on the log
/// values; a view a method could not register drawn at the top edge, as the gross failure it
/// is), every view as a dot beside it, and the 10 mm gross-failure line.
pub(crate) fn mtre_boxplot(path: &Path, title: &str, methods: &[(String, Vec<Option<f64>>)]) -> FigureResult {
    let (lo, hi) = log_range(methods.iter().flat_map(|(_, v)| v.iter().flatten().copied()).chain([10.0]), 0.01);
    let names: Vec<&str> = methods.iter().map(|(n, _)| n.as_str()).collect();
    canvas(path, (160 * methods.len().max(3) as u32 + 120, 520), |area| {
        area.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d((0..methods.len() as i32 - 1).into_segmented(), (lo..hi).log_scale())?;
        let label = |v: &SegmentValue<i32>| match v {
            SegmentValue::CenterOf(i) => names.get(*i as usize).copied().unwrap_or("").to_string(),
            _ => String::new(),
        };
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(methods.len())
            .x_label_formatter(&label)
            .y_desc("mTRE (mm)")
            .label_style(("sans-serif", 14))
            .draw()?;
        let limit = [(SegmentValue::Exact(0), 10.0f32), (SegmentValue::Last, 10.0f32)];
        chart.draw_series(LineSeries::new(limit, RED.mix(0.6).stroke_width(1)))?;
        for (i, (_, views)) in methods.iter().enumerate() {
            let values: Vec<f64> = views.iter().map(|v| v.unwrap_or(f64::from(hi))).collect();
            let key = SegmentValue::CenterOf(i as i32);
            let colour = Palette99::pick(i);
            if let Some([w0, q1, q2, q3, w1]) = log_box(&values) {
                let at = |v: f64| chart.backend_coord(&(key.clone(), (v as f32).clamp(lo, hi)));
                let ((x, y0), (_, y1), (_, ym), (_, y3), (_, y4)) = (at(w0), at(q1), at(q2), at(q3), at(w1));
                let style = colour.stroke_width(2);
                area.draw(&Rectangle::new([(x - 20, y3), (x + 20, y1)], style))?;
                area.draw(&PathElement::new([(x - 20, ym), (x + 20, ym)], style))?;
                for (from, to) in [(y1, y0), (y3, y4)] {
                    area.draw(&PathElement::new([(x, from), (x, to)], colour.stroke_width(1)))?;
                    area.draw(&PathElement::new([(x - 10, to), (x + 10, to)], style))?;
                }
            }
            // Deterministic jitter (pixels) so equal values do not hide each other.
            chart.draw_series(values.iter().enumerate().map(|(j, &v)| {
                let dx = 30 + (j as i32 * 7) % 17;
                EmptyElement::at((key.clone(), (v as f32).clamp(lo, hi)))
                    + Circle::new((dx, 0), 2, Palette99::pick(i).mix(0.7).filled())
            }))?;
        }
        Ok(())
    })
}

/// Fig. 6 right: each landmark's 2D error (px) against its distance from a perfect similarity,
/// 1 - |U^T e| / |e| (both log axes: trained encoders put every pixel within a few 1e-3 of 1).
pub(crate) fn similarity_vs_error(path: &Path, title: &str, points: &[(f32, f64)]) -> FigureResult {
    let (lo, hi) = log_range(points.iter().map(|p| p.1), 0.01);
    let gap = |s: f32| (1.0 - f64::from(s)).max(1e-7);
    let (glo, ghi) = log_range(points.iter().map(|p| gap(p.0)), 1e-7);
    canvas(path, (640, 480), |area| {
        area.fill(&WHITE)?;
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((glo..ghi).log_scale(), (lo..hi).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("1 - similarity  (similarity = |U^T e| / |e|)")
            .y_desc("2D error (px)")
            .x_label_formatter(&|v| format!("{v:.0e}"))
            .label_style(("sans-serif", 14))
            .draw()?;
        chart.draw_series(points.iter().map(|&(s, e)| {
            Circle::new(((gap(s) as f32).clamp(glo, ghi), (e as f32).clamp(lo, hi)), 2, BLUE.mix(0.25).filled())
        }))?;
        Ok(())
    })
}

/// One point of the heatmap figure: its map and where it truly and detectably projects (pixels
/// of the X-ray).
pub(crate) struct HeatmapPoint<'a> {
    pub map: &'a SimilarityMap,
    pub truth: Point2<f64>,
    pub found: Option<Point2<f64>>,
}

/// Fig. 6 left: the X-ray, then each point's similarity map with its true projection (green
/// circle) and its landmark (red cross), 256 px panels. The maps are drawn as -log10(1 - sim),
/// stretched from their minimum to their maximum (viridis): a trained encoder's similarities all
/// lie within a few 1e-3 of 1, and the peak is where they come closest.
pub(crate) fn heatmaps(path: &Path, title: &str, xray: &Image, points: &[HeatmapPoint<'_>]) -> FigureResult {
    const PANEL: u32 = 256;
    const HEADER: u32 = 40;
    const LABEL: u32 = 24;
    let n = points.len() as u32 + 1;
    let size = (n * PANEL + (n + 1) * 8, PANEL + HEADER + LABEL + 8);
    let grey = xray.normalized();
    canvas(path, size, |area| {
        area.fill(&WHITE)?;
        area.draw(&Text::new(title.to_string(), (8, 8), ("sans-serif", 18).into_font()))?;
        let panel_origin = |k: u32| (8 + k * (PANEL + 8), HEADER);
        // The X-ray, nearest-neighbour resampled to the panel.
        let (x0, y0) = panel_origin(0);
        let (h, w) = (grey.height(), grey.width());
        for py in 0..PANEL {
            for px in 0..PANEL {
                let (r, c) = ((py as usize * h) / PANEL as usize, (px as usize * w) / PANEL as usize);
                let g = (grey.get(r, c) * 255.0).round() as u8;
                area.draw_pixel(((x0 + px) as i32, (y0 + py) as i32), &RGBColor(g, g, g))?;
            }
        }
        let to_panel = |k: u32, p: Point2<f64>| {
            let (x, y) = panel_origin(k);
            (
                x as i32 + (p.x * f64::from(PANEL) / w as f64) as i32,
                y as i32 + (p.y * f64::from(PANEL) / h as f64) as i32,
            )
        };
        let label_at = |k: u32| {
            let (x, y) = panel_origin(k);
            (x as i32, (y + PANEL + 4) as i32)
        };
        area.draw(&Text::new("X-ray".to_string(), label_at(0), ("sans-serif", 14).into_font()))?;
        for (i, p) in points.iter().enumerate() {
            let k = i as u32 + 1;
            let (x, y) = panel_origin(k);
            let m = p.map;
            let shown: Vec<f32> = m.values.iter().map(|&v| -(1.0 - v).max(1e-7).log10()).collect();
            let (min, max) = shown.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)));
            let max = if max > min { max } else { min + 1.0 };
            for py in 0..PANEL {
                for px in 0..PANEL {
                    let (r, c) = ((py as usize * m.size) / PANEL as usize, (px as usize * m.size) / PANEL as usize);
                    let v = shown.get(r * m.size + c).copied().unwrap_or(min);
                    let colour: RGBColor = ViridisRGB.get_color_normalized(v, min, max);
                    area.draw_pixel(((x + px) as i32, (y + py) as i32), &colour)?;
                }
            }
            for panel in [0, k] {
                area.draw(&Circle::new(to_panel(panel, p.truth), 6, GREEN.stroke_width(2)))?;
                if let Some(f) = p.found {
                    let (cx, cy) = to_panel(panel, f);
                    area.draw(&PathElement::new([(cx - 5, cy), (cx + 5, cy)], RED.stroke_width(2)))?;
                    area.draw(&PathElement::new([(cx, cy - 5), (cx, cy + 5)], RED.stroke_width(2)))?;
                }
            }
            let error = p.found.map_or("not found".to_string(), |f| format!("{:.1} px", (f - p.truth).norm()));
            let peak = m.peak().map_or(0.0, |(_, v)| v);
            let text = format!("point {}: max {peak:.5}, {error}", m.point);
            area.draw(&Text::new(text, label_at(k), ("sans-serif", 14).into_font()))?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pixels darker than mid-grey in a `w x h` RGB buffer, as (x, y).
    fn dark(buf: &[u8], w: u32) -> Vec<(u32, u32)> {
        buf.chunks_exact(3)
            .enumerate()
            .filter(|(_, p)| p.iter().all(|&c| c < 128))
            .map(|(i, _)| (i as u32 % w, i as u32 / w))
            .collect()
    }

    #[test]
    fn labels_are_drawn_inside_the_box_their_size_estimate_and_anchor_give() {
        let (w, h) = (300u32, 80u32);
        for (name, anchor, x0) in
            [("left", HPos::Left, 150i32), ("centre", HPos::Center, 150), ("right", HPos::Right, 150)]
        {
            let mut buf = vec![255u8; (w * h * 3) as usize];
            let (tw, th);
            {
                let backend = Labelled { inner: BitMapBackend::with_buffer(&mut buf, (w, h)), font: font().unwrap() };
                let area = backend.into_drawing_area();
                let style = TextStyle::from(("sans-serif", 20).into_font())
                    .color(&BLACK)
                    .pos(plotters_backend::text_anchor::Pos::new(anchor, VPos::Top));
                (tw, th) = area.estimate_text_size("Similarity 0.93", &style).unwrap();
                area.draw(&Text::new("Similarity 0.93".to_string(), (x0, 20), style)).unwrap();
                area.present().unwrap();
            }
            assert!(tw > 100 && tw < 200 && th > 15 && th < 30, "estimate {tw} x {th}");
            let ink = dark(&buf, w);
            assert!(ink.len() > 150, "{} dark pixels", ink.len());
            let left = match anchor {
                HPos::Left => x0,
                HPos::Center => x0 - tw as i32 / 2,
                HPos::Right => x0 - tw as i32,
            };
            for &(x, y) in &ink {
                let (x, y) = (x as i32, y as i32);
                assert!(
                    x >= left - 1 && x <= left + tw as i32 + 1 && y >= 19 && y <= 21 + th as i32,
                    "{x},{y} anchored {name}"
                );
            }
            // The ink spans most of the estimated width.
            let (lo, hi) = ink.iter().fold((u32::MAX, 0), |(lo, hi), &(x, _)| (lo.min(x), hi.max(x)));
            assert!((hi - lo) as f64 > 0.9 * tw as f64, "ink {lo}..{hi} of {tw}");
        }
    }

    #[test]
    fn the_heatmap_panel_is_brightest_at_the_maps_peak() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.png");
        // A 64-px map with its peak at cell (x 48, y 16) of a 128 px X-ray: pixel (97, 33).
        let size = 64;
        let values: Vec<f32> = (0..size * size)
            .map(|i| {
                let (x, y) = ((i % size) as f32 - 48.0, (i / size) as f32 - 16.0);
                (-(x * x + y * y) / 18.0).exp()
            })
            .collect();
        let map = SimilarityMap { point: 3, size, values, to_image: (2.0, 2.0) };
        let xray = Image::new(128, 128, (0..128 * 128).map(|i| (i % 128) as f32).collect()).unwrap();
        let p = HeatmapPoint { map: &map, truth: Point2::new(97.0, 33.0), found: Some(Point2::new(20.0, 100.0)) };
        heatmaps(&path, "test", &xray, &[p]).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        // Panel 1 starts at x = 8 + 256 + 8, y = 40 and shows the 128 px X-ray's frame at 256 px:
        // the peak, X-ray pixel (97, 33), lies at (194, 66) of the panel.
        let (x0, y0) = (272u32, 40u32);
        let yellowest = (0..256u32)
            .flat_map(|y| (0..256u32).map(move |x| (x, y)))
            .max_by_key(|&(x, y)| {
                let p = img.get_pixel(x0 + x, y0 + y);
                i32::from(p[0]) + i32::from(p[1]) - i32::from(p[2])
            })
            .unwrap();
        let d = ((yellowest.0 as f64 - 194.0).powi(2) + (yellowest.1 as f64 - 66.0).powi(2)).sqrt();
        assert!(d < 6.0, "the map's yellowest pixel {yellowest:?} is {d:.1} px from its peak");
        // The X-ray panel is a left-to-right grey ramp; the found landmark's red cross is drawn.
        let (a, b) = (img.get_pixel(8 + 10, 40 + 200)[0], img.get_pixel(8 + 240, 40 + 200)[0]);
        assert!(a < 40 && b > 215, "grey ramp {a}..{b}");
        let red = img.pixels().filter(|p| p[0] > 200 && p[1] < 60 && p[2] < 60).count();
        assert!(red > 20, "{red} red pixels");
        // The label under the panel was rendered.
        let text = (y0 + 260..y0 + 280).flat_map(|y| (x0..x0 + 256).map(move |x| (x, y)));
        assert!(text.filter(|&(x, y)| img.get_pixel(x, y)[0] < 100).count() > 50, "no label ink");
    }

    #[test]
    fn box_whiskers_stop_at_the_last_value_inside_the_log_fences() {
        let [w0, q1, q2, q3, w1] = log_box(&[0.1, 0.2, 0.3, 0.4, 100.0]).unwrap();
        assert!((w0 - 0.1).abs() < 1e-9 && (q2 - 0.3).abs() < 1e-9, "{w0} {q2}");
        assert!(q1 > 0.1 && q1 < q2 && q3 > q2 && q3 < 100.0, "{q1} {q3}");
        assert!((w1 - 0.4).abs() < 1e-9, "100 mm is an outlier, drawn as a dot only: whisker {w1}");
        assert_eq!(log_box(&[0.0, f64::NAN]), None);
    }

    #[test]
    fn a_log_axis_covers_its_values_and_the_gross_failure_line() {
        let (lo, hi) = log_range([0.3, 2.0, 40.0].into_iter(), 0.01);
        assert!(lo < 0.3 && hi > 40.0, "{lo}..{hi}");
        let (lo, hi) = log_range([f64::NAN, 0.0].into_iter(), 0.01);
        assert!(lo > 0.0 && hi > lo, "no usable values still give an axis: {lo}..{hi}");
    }
}
