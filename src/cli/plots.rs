//! PNG plots of a reproduction, the analogues of the paper's Figures 2–6: joint tracking, joint
//! errors, torques, terminal error per axis, and the terminal path; and of a sweep, one figure
//! per metric: a line per controller over one parameter, or a heat map per controller over two.
//! Text is drawn with an embedded DejaVu Sans (no system fonts needed).

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{anyhow, Context, Result};
use plotters::prelude::*;
use plotters::style::FontStyle;
use torqued::control::ControllerKind;
use torqued::figures::Figures;
use torqued::reproduce::Run;
use torqued::sweep::SweepResult;

const SIZE: (u32, u32) = (1800, 1100);
/// Samples before this time are left off the y-range (the start-up transient would flatten the
/// rest); the panel says so when anything was off scale.
const RANGE_FROM_S: f64 = 0.1;

static FONT: Once = Once::new();

fn register_font() {
    FONT.call_once(|| {
        for style in [FontStyle::Normal, FontStyle::Bold] {
            // The embedded font is valid TrueType; a failure would only mean missing text.
            let _ = plotters::style::register_font("sans-serif", style, dejavu::sans::regular());
        }
    });
}

fn colour(kind: ControllerKind) -> RGBColor {
    match kind {
        ControllerKind::DfontsmSta => RGBColor(214, 39, 40),
        ControllerKind::FontsmSta => RGBColor(31, 119, 180),
        ControllerKind::Fontsm => RGBColor(44, 160, 44),
    }
}

struct Series {
    label: String,
    colour: RGBColor,
    dashed: bool,
    points: Vec<(f64, f64)>,
}

struct Panel {
    title: String,
    x_label: String,
    y_label: String,
    series: Vec<Series>,
    /// Use all points for the y-range (paths), not only t ≥ RANGE_FROM_S.
    full_range: bool,
    /// A logarithmic y axis (non-positive points are left off).
    log_y: bool,
    /// A dot at every point (sparse series such as a sweep's).
    markers: bool,
}

fn range(panel: &Panel) -> (Range<f64>, Range<f64>, bool) {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    let (mut all_y0, mut all_y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in &panel.series {
        for &(x, y) in &s.points {
            x0 = x0.min(x);
            x1 = x1.max(x);
            all_y0 = all_y0.min(y);
            all_y1 = all_y1.max(y);
            if panel.full_range || x >= RANGE_FROM_S {
                y0 = y0.min(y);
                y1 = y1.max(y);
            }
        }
    }
    if !y0.is_finite() {
        (y0, y1) = (all_y0, all_y1);
    }
    let pad = ((y1 - y0) * 0.06).max(1e-9);
    let clipped = all_y0 < y0 - pad || all_y1 > y1 + pad;
    (x0..x1.max(x0 + 1e-9), (y0 - pad)..(y1 + pad), clipped)
}

fn draw(path: &Path, title: &str, rows: usize, cols: usize, panels: &[Panel]) -> Result<PathBuf> {
    draw_sized(path, SIZE, title, rows, cols, panels)
}

/// Writes an RGB buffer as a PNG with the best compression and adaptive filters (plotters'
/// own encoder uses the defaults, files about twice as large).
fn save_png(path: &Path, rgb: &[u8], (w, h): (u32, u32)) -> Result<()> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder as _;
    let file =
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
    PngEncoder::new_with_quality(
        std::io::BufWriter::new(file),
        CompressionType::Best,
        FilterType::Adaptive,
    )
    .write_image(rgb, w, h, image::ColorType::Rgb8)
    .with_context(|| format!("writing {}", path.display()))
}

/// A number with three significant digits, for axis labels.
fn significant(v: f64) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    format!("{v:.digits$}")
}

/// The panel as drawn: on a log axis its y values are log10 of the data, non-positive ones
/// become gaps.
fn on_axis(panel: &Panel) -> Vec<Vec<(f64, f64)>> {
    panel
        .series
        .iter()
        .map(|s| {
            s.points
                .iter()
                .map(|&(x, y)| match panel.log_y {
                    true if y > 0.0 => (x, y.log10()),
                    true => (x, f64::NAN),
                    false => (x, y),
                })
                .collect()
        })
        .collect()
}

/// Runs of consecutive finite points (a NaN is a gap in the line).
fn segments(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    points
        .split(|(_, y)| !y.is_finite())
        .filter(|s| !s.is_empty())
        .map(<[(f64, f64)]>::to_vec)
        .collect()
}

fn draw_sized(
    path: &Path,
    size: (u32, u32),
    title: &str,
    rows: usize,
    cols: usize,
    panels: &[Panel],
) -> Result<PathBuf> {
    register_font();
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", path.display());
    let mut rgb = vec![0u8; size.0 as usize * size.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        // 36 px, or smaller where the title would not fit the width (≈ 0.55 em per glyph).
        let title_px = 36f64.min(f64::from(size.0) * 1.8 / title.chars().count().max(1) as f64);
        let root = root
            .titled(title, ("sans-serif", title_px))
            .map_err(|e| err(&e))?;
        for (area, panel) in root.split_evenly((rows, cols)).iter().zip(panels) {
            let drawn_points = on_axis(panel);
            let finite = Panel {
                title: String::new(),
                x_label: String::new(),
                y_label: String::new(),
                series: drawn_points
                    .iter()
                    .map(|p| Series {
                        label: String::new(),
                        colour: BLACK,
                        dashed: false,
                        points: p.iter().copied().filter(|(_, y)| y.is_finite()).collect(),
                    })
                    .collect(),
                ..*panel
            };
            let (xr, mut yr, clipped) = range(&finite);
            if panel.markers {
                // Headroom for the legend above a sweep's few points, so it hides none of them.
                yr = yr.start..yr.end + 0.35 * (yr.end - yr.start);
            }
            let caption = if clipped {
                format!("{} (start-up transient off scale)", panel.title)
            } else {
                panel.title.clone()
            };
            let mut chart = ChartBuilder::on(area)
                .caption(caption, ("sans-serif", 26))
                .margin(14)
                .x_label_area_size(52)
                .y_label_area_size(90)
                .build_cartesian_2d(xr, yr)
                .map_err(|e| err(&e))?;
            let log_y = panel.log_y;
            let y_format = move |y: &f64| {
                if log_y {
                    significant(10f64.powf(*y))
                } else {
                    significant(*y)
                }
            };
            chart
                .configure_mesh()
                .x_desc(panel.x_label.as_str())
                .y_desc(panel.y_label.as_str())
                .y_label_formatter(&y_format)
                .label_style(("sans-serif", 20))
                .axis_desc_style(("sans-serif", 22))
                .light_line_style(RGBColor(235, 235, 235))
                .draw()
                .map_err(|e| err(&e))?;
            for (s, points) in panel.series.iter().zip(&drawn_points) {
                let style = ShapeStyle::from(&s.colour).stroke_width(if s.dashed { 2 } else { 3 });
                for (k, segment) in segments(points).into_iter().enumerate() {
                    if panel.markers {
                        chart
                            .draw_series(
                                segment.iter().map(|&p| {
                                    Circle::new(p, 6, ShapeStyle::from(&s.colour).filled())
                                }),
                            )
                            .map_err(|e| err(&e))?;
                    }
                    let pts = segment.into_iter();
                    let drawn = if s.dashed {
                        chart.draw_series(DashedLineSeries::new(pts, 12, 8, style))
                    } else {
                        chart.draw_series(LineSeries::new(pts, style))
                    }
                    .map_err(|e| err(&e))?;
                    // One legend entry per series, on its first segment.
                    if k == 0 {
                        let c = s.colour;
                        drawn.label(s.label.as_str()).legend(move |(x, y)| {
                            PathElement::new(
                                vec![(x, y), (x + 30, y)],
                                ShapeStyle::from(&c).stroke_width(3),
                            )
                        });
                    }
                }
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .label_font(("sans-serif", 20))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| err(&e))?;
        }
        root.present().map_err(|e| err(&e))?;
    }
    save_png(path, &rgb, size)?;
    Ok(path.to_path_buf())
}

/// A value of run, joint, sample.
type Pick<'a> = &'a dyn Fn(&Run, usize, usize) -> f64;

/// (t, f(k)) for every sample of a run.
fn series(run: &Run, f: impl Fn(usize) -> f64) -> Vec<(f64, f64)> {
    let rec = &run.recording;
    (0..rec.t_s.len()).map(|k| (rec.t_s[k], f(k))).collect()
}

fn per_joint(
    runs: &[Run],
    y_label: &str,
    what: &str,
    f: impl Fn(&Run, usize, usize) -> f64,
    reference: Option<Pick>,
) -> Vec<Panel> {
    (0..4)
        .map(|i| {
            let mut s: Vec<Series> = Vec::new();
            if let (Some(r), Some(first)) = (reference, runs.first()) {
                s.push(Series {
                    label: "reference".into(),
                    colour: BLACK,
                    dashed: true,
                    points: series(first, |k| r(first, i, k)),
                });
            }
            s.extend(runs.iter().map(|run| Series {
                label: run.kind.label().into(),
                colour: colour(run.kind),
                dashed: false,
                points: series(run, |k| f(run, i, k)),
            }));
            Panel {
                title: format!("Joint {}: {what}", i + 1),
                x_label: "t (s)".into(),
                y_label: y_label.into(),
                series: s,
                full_range: false,
                log_y: false,
                markers: false,
            }
        })
        .collect()
}

/// Writes the five figures into `dir`; returns their paths.
pub fn write_all(dir: &Path, runs: &[Run]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let q_ref = |r: &Run, i: usize, k: usize| r.recording.q_d[k][i].to_degrees();
    let panels = per_joint(
        runs,
        "q (°)",
        "position",
        |r, i, k| r.recording.q[k][i].to_degrees(),
        Some(&q_ref),
    );
    out.push(draw(
        &dir.join("joint_tracking.png"),
        "Joint position tracking",
        2,
        2,
        &panels,
    )?);
    let panels = per_joint(
        runs,
        "e (°)",
        "tracking error",
        |r, i, k| (r.recording.q_d[k][i] - r.recording.q[k][i]).to_degrees(),
        None,
    );
    out.push(draw(
        &dir.join("joint_errors.png"),
        "Joint tracking errors e = q_d − q",
        2,
        2,
        &panels,
    )?);
    let panels = per_joint(
        runs,
        "τ (N·m)",
        "control torque",
        |r, i, k| r.recording.tau_nm[k][i],
        None,
    );
    out.push(draw(
        &dir.join("torques.png"),
        "Control input torques",
        2,
        2,
        &panels,
    )?);
    let axes = ["x", "y", "z"];
    let panels: Vec<Panel> = (0..3)
        .map(|a| Panel {
            title: format!("Terminal error, base {} axis", axes[a]),
            x_label: "t (s)".into(),
            y_label: "error (mm)".into(),
            series: runs
                .iter()
                .map(|run| Series {
                    label: run.kind.label().into(),
                    colour: colour(run.kind),
                    dashed: false,
                    points: series(run, |k| {
                        (run.recording.tip_m[k][a] - run.recording.tip_d_m[k][a]) * 1e3
                    }),
                })
                .collect(),
            full_range: false,
            log_y: false,
            markers: false,
        })
        .collect();
    out.push(draw(
        &dir.join("terminal_error.png"),
        "Terminal position error per axis",
        3,
        1,
        &panels,
    )?);
    let path_panel = |ax: usize, ay: usize| {
        let mut s = Vec::new();
        if let Some(first) = runs.first() {
            let rec = &first.recording;
            s.push(Series {
                label: "reference".into(),
                colour: BLACK,
                dashed: true,
                points: (0..rec.t_s.len())
                    .map(|k| (rec.tip_d_m[k][ax] * 1e3, rec.tip_d_m[k][ay] * 1e3))
                    .collect(),
            });
        }
        s.extend(runs.iter().map(|run| {
            let rec = &run.recording;
            Series {
                label: run.kind.label().into(),
                colour: colour(run.kind),
                dashed: false,
                points: (0..rec.t_s.len())
                    .map(|k| (rec.tip_m[k][ax] * 1e3, rec.tip_m[k][ay] * 1e3))
                    .collect(),
            }
        }));
        Panel {
            title: format!("Terminal path, {}–{} plane", axes[ax], axes[ay]),
            x_label: format!("{} (mm)", axes[ax]),
            y_label: format!("{} (mm)", axes[ay]),
            series: s,
            full_range: true,
            log_y: false,
            markers: false,
        }
    };
    let panels = [path_panel(0, 1), path_panel(0, 2)];
    out.push(draw(
        &dir.join("terminal_path.png"),
        "Terminal path in the base frame",
        1,
        2,
        &panels,
    )?);
    Ok(out)
}

// ---- Sweeps ----

const SWEEP_LINE_SIZE: (u32, u32) = (960, 560);
const SWEEP_HEAT_SIZE: (u32, u32) = (1800, 650);
/// A metric spanning more than this ratio is drawn on a log scale.
const LOG_SCALE_RATIO: f64 = 30.0;

/// One metric of a sweep, drawn as one figure.
pub struct SweepMetric {
    /// File name, `terminal_rmse.png`.
    pub file: &'static str,
    pub title: &'static str,
    /// Axis or colour-bar label with the unit.
    pub label: &'static str,
    pub value: fn(&Figures) -> f64,
}

/// Whether positive values spanning more than [`LOG_SCALE_RATIO`] call for a log scale.
fn wants_log(values: impl Iterator<Item = f64>) -> bool {
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for v in values.filter(|v| v.is_finite()) {
        if v <= 0.0 {
            return false;
        }
        lo = lo.min(v);
        hi = hi.max(v);
    }
    lo.is_finite() && hi / lo > LOG_SCALE_RATIO
}

/// The metric at every cell, `None` where the run did not go to the end.
fn metric_values(result: &SweepResult, metric: &SweepMetric) -> Vec<Option<f64>> {
    result
        .cells
        .iter()
        .map(|c| c.outcome.figures().map(metric.value))
        .collect()
}

/// Writes one PNG per metric into `dir`: lines per controller for one axis, a heat map per
/// controller for two. `subtitle` names the case, model, sensor and gains.
pub fn write_sweep(
    dir: &Path,
    result: &SweepResult,
    metrics: &[SweepMetric],
    subtitle: &str,
) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let nc = result.controllers.len();
    for metric in metrics {
        let values = metric_values(result, metric);
        let log = wants_log(values.iter().flatten().copied());
        let missing = values.iter().any(Option::is_none);
        let path = dir.join(metric.file);
        let title = subtitle.to_string();
        if let [axis] = &result.axes[..] {
            let series = result
                .controllers
                .iter()
                .enumerate()
                .map(|(c, kind)| Series {
                    label: kind.label().into(),
                    colour: colour(*kind),
                    dashed: false,
                    points: axis
                        .values
                        .iter()
                        .enumerate()
                        .map(|(p, x)| (*x, values[p * nc + c].unwrap_or(f64::NAN)))
                        .collect(),
                })
                .collect();
            let mut caption = metric.title.to_string();
            if log {
                caption.push_str(", log scale");
            }
            if missing {
                caption.push_str(" (gaps: runs that diverged or failed)");
            }
            let panel = Panel {
                title: caption,
                x_label: axis.param.description().into(),
                y_label: metric.label.into(),
                series,
                full_range: true,
                log_y: log,
                markers: true,
            };
            out.push(draw_sized(&path, SWEEP_LINE_SIZE, &title, 1, 1, &[panel])?);
        } else {
            out.push(draw_heat_maps(&path, &title, result, metric, &values, log)?);
        }
    }
    Ok(out)
}

/// Viridis, at five anchors, linearly between them.
fn viridis(t: f64) -> RGBColor {
    const ANCHORS: [(u8, u8, u8); 5] = [
        (68, 1, 84),
        (59, 82, 139),
        (33, 145, 140),
        (94, 201, 98),
        (253, 231, 37),
    ];
    let x = t.clamp(0.0, 1.0) * (ANCHORS.len() - 1) as f64;
    let k = (x.floor() as usize).min(ANCHORS.len() - 2);
    let f = x - k as f64;
    let mix = |a: u8, b: u8| (f64::from(a) * (1.0 - f) + f64::from(b) * f).round() as u8;
    let (a, b) = (ANCHORS[k], ANCHORS[k + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// One heat map per controller, side by side, on one colour scale; each cell carries its value.
fn draw_heat_maps(
    path: &Path,
    title: &str,
    result: &SweepResult,
    metric: &SweepMetric,
    values: &[Option<f64>],
    log: bool,
) -> Result<PathBuf> {
    use plotters::style::text_anchor::{HPos, Pos, VPos};
    register_font();
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", path.display());
    let (ya, xa) = (&result.axes[0], &result.axes[1]);
    let (ny, nx, nc) = (ya.values.len(), xa.values.len(), result.controllers.len());
    let scale = |v: f64| if log { v.log10() } else { v };
    let (lo, hi) = values
        .iter()
        .flatten()
        .map(|v| scale(*v))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    let t_of = |v: f64| {
        if hi > lo {
            (scale(v) - lo) / (hi - lo)
        } else {
            0.5
        }
    };
    let mut rgb = vec![0u8; SWEEP_HEAT_SIZE.0 as usize * SWEEP_HEAT_SIZE.1 as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SWEEP_HEAT_SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let root = root
            .titled(&format!("{title} ({})", metric.label), ("sans-serif", 30))
            .map_err(|e| err(&e))?;
        // Cell i spans [i − ½, i + ½]; a tick at an integer is that cell's value.
        let label = |axis: &torqued::sweep::Axis, at: f64| {
            let i = at.round();
            match axis.values.get(i as usize) {
                Some(v) if (at - i).abs() < 1e-6 && i >= 0.0 => format!("{v}"),
                _ => String::new(),
            }
        };
        let centre = Pos::new(HPos::Center, VPos::Center);
        for (c, area) in root.split_evenly((1, nc)).iter().enumerate() {
            let kind = result.controllers[c];
            let caption = format!(
                "{}: {}{}",
                kind.label(),
                metric.title,
                if log { ", log colour" } else { "" }
            );
            let mut chart = ChartBuilder::on(area)
                .caption(caption, ("sans-serif", 22))
                .margin(12)
                .x_label_area_size(50)
                .y_label_area_size(70)
                .build_cartesian_2d(-0.5..nx as f64 - 0.5, -0.5..ny as f64 - 0.5)
                .map_err(|e| err(&e))?;
            chart
                .configure_mesh()
                .disable_mesh()
                .x_desc(xa.param.description())
                .y_desc(ya.param.description())
                .x_labels(nx)
                .y_labels(ny)
                .x_label_formatter(&|x| label(xa, *x))
                .y_label_formatter(&|y| label(ya, *y))
                .label_style(("sans-serif", 16))
                .axis_desc_style(("sans-serif", 18))
                .draw()
                .map_err(|e| err(&e))?;
            for j in 0..ny {
                for i in 0..nx {
                    let v = values[(j * nx + i) * nc + c];
                    let (fill, text, ink) = match v {
                        Some(v) => {
                            let t = t_of(v);
                            let ink = if t < 0.55 { WHITE } else { BLACK };
                            (viridis(t), significant(v), ink)
                        }
                        None => (RGBColor(200, 200, 200), "×".to_string(), BLACK),
                    };
                    let (x, y) = (i as f64, j as f64);
                    let (x0, y0, x1, y1) = (x - 0.5, y - 0.5, x + 0.5, y + 0.5);
                    chart
                        .draw_series(std::iter::once(Rectangle::new(
                            [(x0, y0), (x1, y1)],
                            fill.filled(),
                        )))
                        .map_err(|e| err(&e))?;
                    if nx * ny <= 400 {
                        let style = TextStyle::from(("sans-serif", 15).into_font())
                            .color(&ink)
                            .pos(centre);
                        chart
                            .draw_series(std::iter::once(Text::new(text, (x, y), style)))
                            .map_err(|e| err(&e))?;
                    }
                }
            }
        }
        root.present().map_err(|e| err(&e))?;
    }
    save_png(path, &rgb, SWEEP_HEAT_SIZE)?;
    Ok(path.to_path_buf())
}
