//! PNG plots of a reproduction, the analogues of the paper's Figures 2–6: joint tracking, joint
//! errors, torques, terminal error per axis, and the terminal path. Text is drawn with an
//! embedded DejaVu Sans (no system fonts needed).

use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Once;

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use plotters::style::FontStyle;
use torqued::control::ControllerKind;
use torqued::reproduce::Run;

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
    register_font();
    let err = |e: &dyn std::fmt::Display| anyhow!("drawing {}: {e}", path.display());
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = root
        .titled(title, ("sans-serif", 36))
        .map_err(|e| err(&e))?;
    for (area, panel) in root.split_evenly((rows, cols)).iter().zip(panels) {
        let (xr, yr, clipped) = range(panel);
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
        chart
            .configure_mesh()
            .x_desc(panel.x_label.as_str())
            .y_desc(panel.y_label.as_str())
            .label_style(("sans-serif", 20))
            .axis_desc_style(("sans-serif", 22))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| err(&e))?;
        for s in &panel.series {
            let style = ShapeStyle::from(&s.colour).stroke_width(if s.dashed { 2 } else { 3 });
            let pts = s.points.iter().copied();
            let drawn = if s.dashed {
                chart.draw_series(DashedLineSeries::new(pts, 12, 8, style))
            } else {
                chart.draw_series(LineSeries::new(pts, style))
            }
            .map_err(|e| err(&e))?;
            let c = s.colour;
            drawn.label(s.label.as_str()).legend(move |(x, y)| {
                PathElement::new(
                    vec![(x, y), (x + 30, y)],
                    ShapeStyle::from(&c).stroke_width(3),
                )
            });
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
