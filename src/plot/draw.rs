//! The sheets, drawn by plotters into an RGB buffer and written as PNG by `image` (plotters'
//! own encoder would bring a second `image` version).

use super::data::{AXIS_LIMIT, Curve, Overlays, PlotError, Series, histogram_bins};
use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use std::error::Error;
use std::ops::Range;
use std::path::Path;

/// DejaVu Sans (Debian's fonts-dejavu-core; licence in `assets/fonts/`), registered with
/// plotters' ab_glyph renderer: the binary draws the same text everywhere, with no font lookup.
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
pub(crate) const FAMILY: &str = "sans-serif";

/// `returns.png`, in pixels.
pub const RETURNS_SIZE: (u32, u32) = (1000, 600);
/// One panel of `losses.png`; the sheet is [`LOSS_COLUMNS`] panels wide, with a
/// [`LOSS_HEADER`]-pixel title and legend above them.
pub const LOSS_PANEL: (u32, u32) = (400, 280);
pub const LOSS_COLUMNS: u32 = 3;
pub const LOSS_HEADER: u32 = 64;
/// `eval-returns.png`, in pixels.
pub const HISTOGRAM_SIZE: (u32, u32) = (800, 500);

/// Matplotlib's tab10: distinct at a glance and for the common colour blindnesses.
const COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The `i`th colour of the sheets' palette (it repeats after ten).
pub(crate) fn color(i: usize) -> RGBColor {
    COLORS[i % COLORS.len()]
}

pub(crate) type DrawResult = Result<(), Box<dyn Error>>;
pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let ok = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok();
        assert!(ok, "the embedded font does not parse");
    });
}

/// Draws into a white `size` bitmap and writes it to `path` as PNG.
pub(crate) fn render(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Area<'_>) -> DrawResult,
) -> Result<(u32, u32), PlotError> {
    register_font();
    let mut buf = vec![255u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        draw(&root)
            .and_then(|()| Ok(root.present()?))
            .map_err(|e| PlotError::Draw {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
    }
    image::save_buffer_with_format(
        path,
        &buf,
        size.0,
        size.1,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )
    .map_err(|source| PlotError::Write {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(size)
}

fn legend_label(s: &Series) -> String {
    if s.grouped {
        format!("{} (mean, min–max of {} runs)", s.label, s.runs.len())
    } else {
        s.label.clone()
    }
}

/// Sheet 1: every series' smoothed episode return against env steps, then the eval results
/// (mean with a bar of one standard deviation each side, joined) and the baselines (dashed),
/// with a legend.
pub fn returns_sheet(
    series: &[Series],
    curves: &[Curve],
    overlays: &Overlays,
    title: &str,
    path: &Path,
) -> Result<(u32, u32), PlotError> {
    render(path, RETURNS_SIZE, |root| {
        let mut extra: Vec<(f64, f64, f64)> = overlays
            .evals
            .iter()
            .flat_map(|e| &e.points)
            .map(|p| (p.step as f64, p.mean - p.std, p.mean + p.std))
            .collect();
        extra.extend(overlays.baselines.iter().map(|b| (0.0, b.value, b.value)));
        let (x, y) = ranges(curves, &extra);
        let x_end = x.end;
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FAMILY, 22))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(72)
            .build_cartesian_2d(x, y)?;
        mesh(&mut chart, "env steps", "episode return", 16)?;
        for (i, (s, c)) in series.iter().zip(curves).enumerate() {
            draw_curve(&mut chart, c, color(i), Some(legend_label(s)))?;
        }
        let mut next = series.len();
        for e in &overlays.evals {
            let c = color(next);
            next += 1;
            // The bars as plain lines: plotters' ErrorBar needs a feature of its own.
            chart.draw_series(e.points.iter().map(|p| {
                let x = p.step as f64;
                PathElement::new(
                    vec![(x, p.mean - p.std), (x, p.mean + p.std)],
                    c.stroke_width(2),
                )
            }))?;
            chart.draw_series(
                e.points
                    .iter()
                    .map(|p| Circle::new((p.step as f64, p.mean), 4, c.filled())),
            )?;
            let fewest = e.points.iter().map(|p| p.episodes).min().unwrap_or(0);
            let most = e.points.iter().map(|p| p.episodes).max().unwrap_or(0);
            let episodes = if fewest == most {
                format!("{most}")
            } else {
                format!("{fewest}–{most}")
            };
            chart
                .draw_series(LineSeries::new(
                    e.points.iter().map(|p| (p.step as f64, p.mean)),
                    c.stroke_width(2),
                ))?
                .label(format!(
                    "{} (eval, mean ± std of {episodes} episodes)",
                    e.label
                ))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
        }
        for b in &overlays.baselines {
            let c = color(next);
            next += 1;
            chart
                .draw_series(DashedLineSeries::new(
                    [(0.0, b.value), (x_end, b.value)],
                    8,
                    6,
                    c.stroke_width(2),
                ))?
                .label(format!("{} = {}", b.label, value_label(b.value)))
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 8, y)], c.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FAMILY, 15))
            .draw()?;
        Ok(())
    })
}

/// Sheet 2: one panel per loss, every series in each, the legend above them all.
pub fn loss_sheet(
    series: &[Series],
    panels: &[(String, Vec<Curve>)],
    title: &str,
    path: &Path,
) -> Result<(u32, u32), PlotError> {
    let rows = (panels.len() as u32).div_ceil(LOSS_COLUMNS).max(1);
    let size = (
        LOSS_PANEL.0 * LOSS_COLUMNS,
        LOSS_HEADER + LOSS_PANEL.1 * rows,
    );
    render(path, size, |root| {
        let (header, body) = root.split_vertically(LOSS_HEADER);
        header.draw_text(title, &(FAMILY, 20).into_font().color(&BLACK), (16, 8))?;
        let style = (FAMILY, 15).into_font().color(&BLACK);
        let (mut x, mut y) = (16i32, 38i32);
        for (i, s) in series.iter().enumerate() {
            let label = legend_label(s);
            let (w, _) = header.estimate_text_size(&label, &style)?;
            if x > 16 && x + 26 + w as i32 > size.0 as i32 - 16 {
                (x, y) = (16, y + 20);
            }
            header.draw(&PathElement::new(
                vec![(x, y + 8), (x + 20, y + 8)],
                color(i).stroke_width(3),
            ))?;
            header.draw_text(&label, &style, (x + 26, y))?;
            x += 26 + w as i32 + 24;
        }
        let cells = body.split_evenly((rows as usize, LOSS_COLUMNS as usize));
        for ((name, curves), cell) in panels.iter().zip(&cells) {
            let (x, y) = ranges(curves, &[]);
            let mut chart = ChartBuilder::on(cell)
                .caption(name, (FAMILY, 15))
                .margin(8)
                .x_label_area_size(24)
                .y_label_area_size(56)
                .build_cartesian_2d(x, y)?;
            mesh(&mut chart, "", "", 13)?;
            for (i, c) in curves.iter().enumerate() {
                draw_curve(&mut chart, c, color(i), None)?;
            }
        }
        Ok(())
    })
}

/// `octorm eval`'s histogram of episode returns, the mean marked.
pub fn return_histogram(
    returns: &[f64],
    title: &str,
    path: &Path,
) -> Result<(u32, u32), PlotError> {
    let bins = histogram_bins(returns);
    let n = returns.len().max(1) as f64;
    let mean = returns.iter().sum::<f64>() / n;
    let std = (returns.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
    let whole = bins
        .first()
        .is_some_and(|b| b.hi - b.lo == 1.0 && b.lo.fract() != 0.0);
    render(path, HISTOGRAM_SIZE, |root| {
        let x = match (bins.first(), bins.last()) {
            (Some(a), Some(b)) => a.lo..b.hi,
            _ => 0.0..1.0,
        };
        let top = bins.iter().map(|b| b.count).max().unwrap_or(0).max(1) as f64 * 1.15;
        let mut chart = ChartBuilder::on(root)
            .caption(title, (FAMILY, 20))
            .margin(16)
            .x_label_area_size(48)
            .y_label_area_size(64)
            .build_cartesian_2d(x, 0.0..top)?;
        chart
            .configure_mesh()
            .x_desc("episode return")
            .y_desc("episodes")
            .x_label_formatter(&|v| {
                // Bars of whole-number returns are centred on them: ticks between say nothing.
                if whole && v.fract() != 0.0 {
                    String::new()
                } else {
                    value_label(*v)
                }
            })
            .y_label_formatter(&|v| {
                if v.fract() == 0.0 {
                    format!("{v:.0}")
                } else {
                    String::new()
                }
            })
            .label_style((FAMILY, 14))
            .axis_desc_style((FAMILY, 16))
            .light_line_style(RGBColor(238, 238, 238))
            .draw()?;
        chart.draw_series(bins.iter().filter(|b| b.count > 0).map(|b| {
            Rectangle::new(
                [(b.lo, 0.0), (b.hi, b.count as f64)],
                color(0).mix(0.75).filled(),
            )
        }))?;
        chart.draw_series(
            bins.iter()
                .filter(|b| b.count > 0)
                .map(|b| Rectangle::new([(b.lo, 0.0), (b.hi, b.count as f64)], BLACK.mix(0.6))),
        )?;
        let red = color(3);
        chart
            .draw_series(LineSeries::new(
                [(mean, 0.0), (mean, top)],
                red.stroke_width(2),
            ))?
            .label(format!("mean {mean:.2} ± {std:.2}"))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], red.stroke_width(2)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.4))
            .label_font((FAMILY, 15))
            .draw()?;
        Ok(())
    })
}

fn mesh(chart: &mut Chart<'_, '_>, x_desc: &str, y_desc: &str, font: u32) -> DrawResult {
    let mut m = chart.configure_mesh();
    m.x_label_formatter(&|v| step_label(*v))
        .y_label_formatter(&|v| value_label(*v))
        .x_labels(if font < 16 { 5 } else { 10 })
        .y_labels(if font < 16 { 6 } else { 10 })
        .label_style((FAMILY, font))
        .axis_desc_style((FAMILY, font + 1))
        .light_line_style(RGBColor(238, 238, 238));
    if !x_desc.is_empty() {
        m.x_desc(x_desc).y_desc(y_desc);
    }
    m.draw()?;
    Ok(())
}

/// A run as its raw values (faint) under their smoothed line; a group as its mean over a band
/// from its lowest to its highest run.
fn draw_curve(
    chart: &mut Chart<'_, '_>,
    curve: &Curve,
    color: RGBColor,
    label: Option<String>,
) -> DrawResult {
    let line: Vec<(f64, f64)> = match curve {
        Curve::Run { raw, smooth } => {
            chart.draw_series(LineSeries::new(raw.iter().copied(), color.mix(0.25)))?;
            smooth.clone()
        }
        Curve::Group(band) => {
            let outline: Vec<(f64, f64)> = band
                .iter()
                .map(|b| (b.x, b.hi))
                .chain(band.iter().rev().map(|b| (b.x, b.lo)))
                .collect();
            chart.draw_series(std::iter::once(Polygon::new(
                outline,
                color.mix(0.2).filled(),
            )))?;
            band.iter().map(|b| (b.x, b.mean)).collect()
        }
    };
    // A single point draws no line: it is shown as a dot.
    if line.len() == 1 {
        chart.draw_series(std::iter::once(Circle::new(line[0], 3, color.filled())))?;
    }
    let drawn = chart.draw_series(LineSeries::new(line, color.stroke_width(2)))?;
    if let Some(label) = label {
        drawn.label(label).legend(move |(x, y)| {
            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
        });
    }
    Ok(())
}

/// The axes' ranges: env steps from 0, values with a margin so no line runs along a border.
/// `extra` holds further `(step, low, high)` spans to keep in view (eval bars, baselines).
fn ranges(curves: &[Curve], extra: &[(f64, f64, f64)]) -> (Range<f64>, Range<f64>) {
    let (mut x1, mut lo, mut hi) = (0f64, f64::INFINITY, f64::NEG_INFINITY);
    let mut see = |x: f64, a: f64, b: f64| {
        x1 = x1.max(x);
        lo = lo.min(a);
        hi = hi.max(b);
    };
    for c in curves {
        match c {
            Curve::Run { raw, smooth } => {
                for &(x, y) in raw.iter().chain(smooth) {
                    see(x, y, y);
                }
            }
            Curve::Group(band) => {
                for b in band {
                    see(b.x, b.lo, b.hi);
                }
            }
        }
    }
    for &(x, a, b) in extra {
        see(x, a, b);
    }
    if lo > hi {
        (lo, hi) = (0.0, 1.0);
    }
    let (lo, hi) = (lo.max(-AXIS_LIMIT), hi.min(AXIS_LIMIT));
    let pad = if hi > lo {
        (hi - lo) * 0.05
    } else {
        lo.abs().max(1.0) * 0.1
    };
    (0.0..x1.max(1.0) * 1.01, lo - pad..hi + pad)
}

/// Env steps as people write them: 800, 2.5k, 1.2M.
fn step_label(v: f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{}M", trimmed(v / 1e6, 2))
    } else if a >= 1e3 {
        format!("{}k", trimmed(v / 1e3, 2))
    } else {
        format!("{v:.0}")
    }
}

/// A value with three significant digits, exponent form only when tiny or huge.
pub(crate) fn value_label(v: f64) -> String {
    let a = v.abs();
    if a < 1e-12 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{v:.1e}")
    } else {
        let decimals = (2 - a.log10().floor() as i32).clamp(0, 5) as usize;
        trimmed(v, decimals)
    }
}

fn trimmed(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_labels_are_short() {
        assert_eq!(step_label(0.0), "0");
        assert_eq!(step_label(800.0), "800");
        assert_eq!(step_label(2500.0), "2.5k");
        assert_eq!(step_label(100_000.0), "100k");
        assert_eq!(step_label(1_200_000.0), "1.2M");
        assert_eq!(value_label(0.0), "0");
        assert_eq!(value_label(-6.25), "-6.25");
        assert_eq!(value_label(0.125), "0.125");
        assert_eq!(value_label(1234.0), "1234");
        assert_eq!(value_label(0.0001), "1.0e-4");
        assert_eq!(value_label(2.0), "2");
    }

    #[test]
    fn values_near_the_largest_float_plot_in_finite_ranges() {
        let curve = Curve::Run {
            raw: vec![(1.0, f64::MAX), (2.0, -f64::MAX)],
            smooth: vec![],
        };
        let (x, y) = ranges(&[curve], &[]);
        assert!(x.end.is_finite() && y.start.is_finite() && y.end.is_finite());
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.png");
        return_histogram(&[f64::MAX, -f64::MAX, 0.0], "huge", &path).unwrap();
        assert!(path.is_file());
    }

    #[test]
    fn ranges_pad_and_survive_flat_or_empty_curves() {
        let flat = Curve::Run {
            raw: vec![(10.0, 3.0)],
            smooth: vec![(10.0, 3.0)],
        };
        let (x, y) = ranges(&[flat], &[]);
        assert_eq!(x.start, 0.0);
        assert!(x.end > 10.0);
        assert!(y.start < 3.0 && y.end > 3.0);
        let (x, y) = ranges(&[Curve::Group(vec![])], &[]);
        assert!(x.end > x.start && y.end > y.start);
        // Eval bars and baselines stay in view.
        let (x, y) = ranges(&[], &[(5000.0, -8.0, 2.0), (0.0, 12.0, 12.0)]);
        assert!(x.end > 5000.0);
        assert!(y.start < -8.0 && y.end > 12.0);
    }

    #[test]
    fn a_histogram_is_a_png_of_its_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.png");
        let size = return_histogram(&[-3.0, -1.0, -1.0, 2.0], "returns", &path).unwrap();
        assert_eq!(size, HISTOGRAM_SIZE);
        let img = image::open(&path).unwrap();
        assert_eq!((img.width(), img.height()), HISTOGRAM_SIZE);
        // Something besides the white background was drawn (bars, axes, text).
        let rgb = img.to_rgb8();
        let inked = rgb.pixels().filter(|p| p.0 != [255, 255, 255]).count();
        assert!(inked > 5_000, "{inked} non-white pixels");
    }
}
