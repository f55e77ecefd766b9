//! An experiment spec as a TOML file (what `torqued experiment submit` reads; see
//! `examples/experiment-*.toml`). The file becomes the same [`pb::ExperimentSpec`] a gRPC client
//! sends and is checked by the same [`plan::plan`]; errors say `file:line: field: reason`.
//!
//! ```toml
//! name = "paper comparison"
//! target = "sim"
//! model = "paper-arm"            # or model_file = "my-arm.toml" (relative to this file)
//! case = "paper-benchmark"       # or a [custom_case] table
//! duration_s = 10.0              # optional: the case's own
//! repetitions = 1
//! priority = 0
//! not_before = 2026-12-14T08:00:00Z   # optional, with an offset
//!
//! [sim]
//! sensor = "hall"                # or "ideal"
//! mismatch = { mass = 1.2 }      # scale factors of the true arm
//! disturbance = { kind = "sine", amplitude_nm = [1, 1, 0.5, 0.2], frequency_hz = 1.0 }
//!
//! [[controllers]]
//! kind = "dfontsm-sta"           # fontsm, fontsm-sta, dfontsm-sta
//! gains = "paper-sim"            # a preset, or one [[controllers.joints]] table per joint
//! ```
//!
//! A tuning job instead of a comparison (one controller, whose gains are the start point):
//!
//! ```toml
//! [tune]
//! budget = 200                   # simulated runs, whole generations of CMA-ES
//! seed = 1                       # optional (1)
//! chattering_weight_mm_per_nm = 1.0   # optional (1)
//! sigma0 = 1.0                   # optional (1)
//! ```
//!
//! A custom case is a sinusoid per joint:
//! `[custom_case] initial_q_rad = [...]`, `duration_s = 5.0`, and one `[[custom_case.joints]]`
//! with `amplitude_rad`, `frequency_hz`, `phase_rad`, `offset_rad` per joint. Waypoint and
//! minimum-jerk trajectories are available through the gRPC API only.

use std::path::Path;

use serde::Deserialize;
use toml::Spanned;

use crate::config_file::{self, Source};
use crate::control::ControllerKind;
use crate::wire::proto::v1 as pb;

use super::plan;

/// A spec file that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum SpecFileError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}:{line}: {message}")]
    Invalid {
        path: String,
        line: usize,
        message: String,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSpec {
    name: Spanned<String>,
    target: Spanned<String>,
    model: Option<Spanned<String>>,
    model_file: Option<Spanned<String>>,
    case: Option<Spanned<String>>,
    custom_case: Option<Spanned<FileCustomCase>>,
    duration_s: Option<Spanned<f64>>,
    #[serde(default)]
    repetitions: Option<Spanned<u32>>,
    #[serde(default)]
    priority: i32,
    not_before: Option<Spanned<toml::value::Datetime>>,
    control_period_s: Option<Spanned<f64>>,
    sim: Option<Spanned<FileSim>>,
    tune: Option<Spanned<FileTune>>,
    controllers: Vec<Spanned<FileController>>,
}

/// `[tune]`: the spec is a tuning job (`spec.tune`).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileTune {
    budget: u32,
    #[serde(default = "default_seed")]
    seed: u64,
    chattering_weight_mm_per_nm: Option<f64>,
    #[serde(default)]
    sigma0: f64,
}

/// `torqued tune`'s default seed.
fn default_seed() -> u64 {
    1
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileCustomCase {
    initial_q_rad: Vec<f64>,
    duration_s: f64,
    joints: Vec<FileSineJoint>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSineJoint {
    amplitude_rad: f64,
    frequency_hz: f64,
    #[serde(default)]
    phase_rad: f64,
    #[serde(default)]
    offset_rad: f64,
}

impl FileSineJoint {
    fn to_proto(&self) -> pb::SineJoint {
        pb::SineJoint {
            amplitude_rad: self.amplitude_rad,
            frequency_hz: self.frequency_hz,
            phase_rad: self.phase_rad,
            offset_rad: self.offset_rad,
        }
    }
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileSim {
    #[serde(default)]
    sensor: Option<Spanned<String>>,
    #[serde(default)]
    mismatch: Option<FileMismatch>,
    #[serde(default)]
    disturbance: Option<FileDisturbance>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
struct FileMismatch {
    mass: f64,
    inertia: f64,
    friction: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields, tag = "kind", rename_all = "lowercase")]
enum FileDisturbance {
    Step {
        start_s: f64,
        torque_nm: Vec<f64>,
    },
    Sine {
        amplitude_nm: Vec<f64>,
        frequency_hz: f64,
    },
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileController {
    kind: String,
    gains: Option<String>,
    joints: Option<Vec<toml::Table>>,
}

/// Serde mirrors of the gain messages (the generated types do not derive `Deserialize`).
mod gains {
    use serde::Deserialize;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Fontsm {
        pub k: f64,
        pub alpha: f64,
        pub lambda: f64,
        pub k1: f64,
        pub k2: f64,
        pub b: f64,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct FontsmSta {
        pub k: f64,
        pub alpha: f64,
        pub lambda: f64,
        pub rho1: f64,
        pub rho3: f64,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct DfontsmSta {
        pub k0: f64,
        pub delta0: f64,
        pub rho0: f64,
        pub alpha_kappa: f64,
        pub alpha: f64,
        pub lambda: f64,
        pub rho1: f64,
        pub rho3: f64,
    }
}

/// The `[[controllers]]` of a gains file (`torqued tune --out` writes one; its other tables are
/// ignored here), converted like a spec's; errors name the file and line.
pub fn parse_controllers(
    text: &str,
    path: &Path,
) -> Result<Vec<pb::ControllerSpec>, SpecFileError> {
    #[derive(Deserialize)]
    struct ControllersOnly {
        controllers: Vec<toml::Spanned<FileController>>,
    }
    let shown = path.display().to_string();
    let src = Source::new(&shown, text);
    let f: ControllersOnly = src.parse().map_err(|e| SpecFileError::Invalid {
        path: shown.clone(),
        line: e.line,
        message: e.message,
    })?;
    f.controllers
        .iter()
        .enumerate()
        .map(|(i, c)| {
            controller(c.get_ref()).map_err(|m| SpecFileError::Invalid {
                path: shown.clone(),
                line: src.line_of(c),
                message: format!("controllers[{i}].{m}"),
            })
        })
        .collect()
}

/// Reads, converts and checks a spec file.
pub fn load(path: &Path) -> Result<pb::ExperimentSpec, SpecFileError> {
    let text = config_file::read(path).map_err(|e| SpecFileError::Read {
        path: e.path,
        source: e.source,
    })?;
    parse(&text, path)
}

/// Converts and checks spec text; `path` names it in errors and anchors `model_file`.
pub fn parse(text: &str, path: &Path) -> Result<pb::ExperimentSpec, SpecFileError> {
    let shown = path.display().to_string();
    let src = Source::new(&shown, text);
    let at = |line: usize, message: String| SpecFileError::Invalid {
        path: shown.clone(),
        line,
        message,
    };
    let line = |span: std::ops::Range<usize>| src.line(span);
    let f: FileSpec = src.parse().map_err(|e| at(e.line, e.message))?;
    let mut lines: Vec<(&str, usize)> = vec![
        ("spec.name", line(f.name.span())),
        ("spec.target", line(f.target.span())),
    ];
    let model = match (&f.model, &f.model_file) {
        (Some(_), Some(m)) => {
            return Err(at(
                line(m.span()),
                "model_file: give model or model_file, not both".into(),
            ))
        }
        (Some(m), None) => {
            lines.push(("spec.model", line(m.span())));
            Some(pb::arm_model_spec::Source::Preset(m.get_ref().clone()))
        }
        (None, Some(m)) => {
            lines.push(("spec.model", line(m.span())));
            let p = path.parent().unwrap_or(Path::new(".")).join(m.get_ref());
            let toml = std::fs::read_to_string(&p).map_err(|e| {
                at(
                    line(m.span()),
                    format!("model_file: cannot read {}: {e}", p.display()),
                )
            })?;
            Some(pb::arm_model_spec::Source::Toml(toml))
        }
        (None, None) => None,
    };
    let case = match (&f.case, &f.custom_case) {
        (Some(_), Some(c)) => {
            return Err(at(
                line(c.span()),
                "custom_case: give case or custom_case, not both".into(),
            ))
        }
        (Some(c), None) => {
            lines.push(("spec.case", line(c.span())));
            Some(pb::case_spec::Kind::Preset(c.get_ref().clone()))
        }
        (None, Some(c)) => {
            lines.push(("spec.case", line(c.span())));
            let c = c.get_ref();
            Some(pb::case_spec::Kind::Custom(pb::CustomCase {
                trajectory: Some(pb::Trajectory {
                    kind: Some(pb::trajectory::Kind::Sinusoid(pb::Sinusoid {
                        joints: c.joints.iter().map(FileSineJoint::to_proto).collect(),
                    })),
                }),
                initial_q_rad: c.initial_q_rad.clone(),
                duration_s: c.duration_s,
            }))
        }
        (None, None) => None,
    };
    let spanned_f64 = |v: &Option<Spanned<f64>>, field: &'static str, lines: &mut Vec<_>| {
        v.as_ref().map_or(0.0, |s| {
            lines.push((field, line(s.span())));
            *s.get_ref()
        })
    };
    let duration_s = spanned_f64(&f.duration_s, "spec.duration_s", &mut lines);
    let control_period_s = spanned_f64(&f.control_period_s, "spec.control_period_s", &mut lines);
    let repetitions = f.repetitions.as_ref().map_or(0, |r| {
        lines.push(("spec.repetitions", line(r.span())));
        *r.get_ref()
    });
    let not_before_unix_ms = match &f.not_before {
        None => 0,
        Some(d) => {
            lines.push(("spec.not_before_unix_ms", line(d.span())));
            unix_ms(d.get_ref())
                .map_err(|reason| at(line(d.span()), format!("not_before: {reason}")))?
        }
    };
    let sim = match &f.sim {
        None => None,
        Some(s) => {
            lines.push(("spec.sim", line(s.span())));
            let s = s.get_ref();
            let sensor = match &s.sensor {
                None => pb::SensorKind::Ideal,
                Some(named) => match named.get_ref().as_str() {
                    "ideal" => pb::SensorKind::Ideal,
                    "hall" => pb::SensorKind::Hall,
                    other => {
                        return Err(at(
                            line(named.span()),
                            format!("sim.sensor: unknown sensor '{other}' (ideal, hall)"),
                        ))
                    }
                },
            };
            Some(pb::SimSpec {
                sensor: sensor as i32,
                mismatch: s.mismatch.as_ref().map(|m| pb::ModelMismatch {
                    mass: m.mass,
                    inertia: m.inertia,
                    friction: m.friction,
                }),
                disturbance: s.disturbance.as_ref().map(|d| pb::Disturbance {
                    kind: Some(match d {
                        FileDisturbance::Step { start_s, torque_nm } => {
                            pb::disturbance::Kind::Step(pb::StepDisturbance {
                                start_s: *start_s,
                                torque_nm: torque_nm.clone(),
                            })
                        }
                        FileDisturbance::Sine {
                            amplitude_nm,
                            frequency_hz,
                        } => pb::disturbance::Kind::Sine(pb::SineDisturbance {
                            amplitude_nm: amplitude_nm.clone(),
                            frequency_hz: *frequency_hz,
                        }),
                    }),
                }),
            })
        }
    };
    let tune = f.tune.as_ref().map(|t| {
        lines.push(("spec.tune", line(t.span())));
        let t = t.get_ref();
        pb::TuneSpec {
            budget: t.budget,
            seed: t.seed,
            chattering_weight_mm_per_nm: t.chattering_weight_mm_per_nm,
            sigma0: t.sigma0,
        }
    });
    let mut controllers = Vec::new();
    let mut controller_lines = Vec::new();
    for (i, c) in f.controllers.iter().enumerate() {
        let l = line(c.span());
        controller_lines.push(l);
        controllers
            .push(controller(c.get_ref()).map_err(|m| at(l, format!("controllers[{i}].{m}")))?);
    }
    let spec = pb::ExperimentSpec {
        name: f.name.get_ref().clone(),
        target: f.target.get_ref().clone(),
        model: model.map(|source| pb::ArmModelSpec {
            source: Some(source),
        }),
        controllers,
        case: case.map(|kind| pb::CaseSpec { kind: Some(kind) }),
        duration_s,
        sim,
        repetitions,
        priority: f.priority,
        not_before_unix_ms,
        control_period_s,
        tune,
    };
    plan::plan(&spec).map_err(|e| {
        // The line of the field the error names (its first part after "spec.").
        let l = if let Some(rest) = e.field.strip_prefix("spec.controllers[") {
            rest.split(']')
                .next()
                .and_then(|i| i.parse::<usize>().ok())
                .and_then(|i| controller_lines.get(i).copied())
        } else {
            // The longest key that is the field or its parent: `spec.case` for
            // `spec.case.custom.duration_s`, never `spec.case` for a `spec.case_x`.
            lines
                .iter()
                .filter(|(key, _)| {
                    e.field.strip_prefix(key).is_some_and(|rest| {
                        rest.is_empty() || rest.starts_with('.') || rest.starts_with('[')
                    })
                })
                .max_by_key(|(key, _)| key.len())
                .map(|(_, l)| *l)
        };
        let shown = e
            .field
            .strip_prefix("spec.")
            .unwrap_or(&e.field)
            .to_string();
        at(l.unwrap_or(1), format!("{shown}: {}", e.reason))
    })?;
    Ok(spec)
}

fn controller(c: &FileController) -> Result<pb::ControllerSpec, String> {
    use pb::controller_spec::Gains;
    let kind = ControllerKind::by_id(&c.kind.replace('-', "_")).ok_or_else(|| {
        format!(
            "kind: unknown controller '{}' (fontsm, fontsm-sta, dfontsm-sta)",
            c.kind
        )
    })?;
    let gains = match (&c.gains, &c.joints) {
        (Some(_), Some(_)) => return Err("gains: give a preset or joints, not both".into()),
        (None, None) => {
            return Err(
                "gains: required (a preset such as \"paper-sim\", or [[controllers.joints]])"
                    .into(),
            )
        }
        (Some(p), None) => Gains::Preset(p.clone()),
        (None, Some(joints)) => {
            fn each<T: serde::de::DeserializeOwned>(
                joints: &[toml::Table],
            ) -> Result<Vec<T>, String> {
                joints
                    .iter()
                    .enumerate()
                    .map(|(j, t)| {
                        t.clone()
                            .try_into()
                            .map_err(|e: toml::de::Error| format!("joints[{j}]: {}", e.message()))
                    })
                    .collect()
            }
            match kind {
                ControllerKind::Fontsm => Gains::Fontsm(pb::FontsmGainSet {
                    joints: each::<gains::Fontsm>(joints)?
                        .into_iter()
                        .map(|g| pb::FontsmGains {
                            k: g.k,
                            alpha: g.alpha,
                            lambda: g.lambda,
                            k1: g.k1,
                            k2: g.k2,
                            b: g.b,
                        })
                        .collect(),
                }),
                ControllerKind::FontsmSta => Gains::FontsmSta(pb::FontsmStaGainSet {
                    joints: each::<gains::FontsmSta>(joints)?
                        .into_iter()
                        .map(|g| pb::FontsmStaGains {
                            k: g.k,
                            alpha: g.alpha,
                            lambda: g.lambda,
                            rho1: g.rho1,
                            rho3: g.rho3,
                        })
                        .collect(),
                }),
                ControllerKind::DfontsmSta => Gains::DfontsmSta(pb::DfontsmStaGainSet {
                    joints: each::<gains::DfontsmSta>(joints)?
                        .into_iter()
                        .map(|g| pb::DfontsmStaGains {
                            k0: g.k0,
                            delta0: g.delta0,
                            rho0: g.rho0,
                            alpha_kappa: g.alpha_kappa,
                            alpha: g.alpha,
                            lambda: g.lambda,
                            rho1: g.rho1,
                            rho3: g.rho3,
                        })
                        .collect(),
                }),
            }
        }
    };
    Ok(pb::ControllerSpec {
        kind: super::kind(kind),
        gains: Some(gains),
    })
}

/// A TOML offset date-time as milliseconds since the Unix epoch.
fn unix_ms(d: &toml::value::Datetime) -> Result<i64, String> {
    let (Some(date), Some(time), Some(offset)) = (d.date, d.time, d.offset) else {
        return Err("a date, a time and an offset, e.g. 2026-12-14T08:00:00Z".into());
    };
    let (y, m, day) = (
        i64::from(date.year),
        i64::from(date.month),
        i64::from(date.day),
    );
    // Days from 1970-01-01 to the date (H. Hinnant's days_from_civil).
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * ((m + 9) % 12) + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    let secs = days * 86_400
        + i64::from(time.hour) * 3600
        + i64::from(time.minute) * 60
        + i64::from(time.second.unwrap_or(0));
    let offset_min = match offset {
        toml::value::Offset::Z => 0,
        toml::value::Offset::Custom { minutes } => i64::from(minutes),
    };
    Ok((secs - offset_min * 60) * 1000 + i64::from(time.nanosecond.unwrap_or(0) / 1_000_000))
}

#[cfg(test)]
mod tests {
    use super::*;

    const PAPER: &str = r#"
name = "paper comparison"
target = "sim"
model = "paper-arm"
case = "paper-benchmark"
duration_s = 2.0

[sim]
sensor = "hall"

[[controllers]]
kind = "dfontsm-sta"
gains = "paper-sim"

[[controllers]]
kind = "fontsm-sta"
gains = "paper-sim"
"#;

    fn err(text: &str) -> String {
        parse(text, Path::new("x.toml")).unwrap_err().to_string()
    }

    #[test]
    fn a_spec_file_becomes_the_same_message_a_client_sends() {
        let s = parse(PAPER, Path::new("x.toml")).unwrap();
        assert_eq!(s.controllers.len(), 2);
        assert_eq!(s.sim.unwrap().sensor, pb::SensorKind::Hall as i32);
        assert_eq!(s.duration_s, 2.0);
    }

    #[test]
    fn errors_give_the_file_and_the_line() {
        assert_eq!(
            err(&PAPER.replace(
                "gains = \"paper-sim\"\n\n[[controllers]]",
                "gains = \"nope\"\n\n[[controllers]]"
            )),
            "x.toml:11: controllers[0].preset: unknown preset 'nope' (paper-sim, paper-experiment)"
        );
        assert_eq!(
            err(&PAPER.replace("duration_s = 2.0", "duration_s = -2.0")),
            "x.toml:6: duration_s: must be > 0 s (or 0 for the case's own), got -2"
        );
        assert!(
            err(&PAPER.replace("target = \"sim\"", "target = \"arm 1\""))
                .starts_with("x.toml:3: target: 'arm 1': ' ' is not one of")
        );
        assert!(
            err(&PAPER.replace("kind = \"fontsm-sta\"", "kind = \"pid\""))
                .starts_with("x.toml:15: controllers[1].kind: unknown controller 'pid'")
        );
        let e = err(&PAPER.replace("sensor = \"hall\"", "sensor = \"hall\"\ncolour = 1"));
        assert!(e.starts_with("x.toml:10: unknown field `colour`"), "{e}");
    }

    #[test]
    fn the_example_spec_files_are_valid() {
        for name in [
            "experiment-paper.toml",
            "experiment-custom.toml",
            "experiment-arm.toml",
            "experiment-tune.toml",
        ] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("examples")
                .join(name);
            let spec = load(&path).unwrap_or_else(|e| panic!("{e}"));
            let p = plan::plan(&spec).unwrap();
            assert!(p.runs_total() > 0, "{name}");
        }
    }

    #[test]
    fn a_tune_table_makes_a_tuning_job_and_its_errors_have_a_line() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/experiment-tune.toml");
        let text = std::fs::read_to_string(&path).unwrap();
        let spec = parse(&text, &path).unwrap();
        let t = spec.tune.unwrap();
        assert_eq!((t.budget, t.seed, t.sigma0), (200, 1, 1.0));
        assert_eq!(t.chattering_weight_mm_per_nm, Some(1.0));
        let p = plan::plan(&spec).unwrap();
        assert_eq!(p.runs_total(), 198);
        let bad = text.replace("budget = 200", "budget = 4");
        let e = parse(&bad, Path::new("t.toml")).unwrap_err().to_string();
        let line = text.lines().position(|l| l == "[tune]").unwrap() + 1;
        assert!(
            e.starts_with(&format!(
                "t.toml:{line}: tune.budget: 4 runs is less than one generation"
            )),
            "{e}"
        );
    }

    #[test]
    fn explicit_gains_and_start_times_parse() {
        let text = PAPER.replace(
            "kind = \"fontsm-sta\"\ngains = \"paper-sim\"",
            "kind = \"fontsm-sta\"\njoints = [\n{ k = 1, alpha = 0.5, lambda = 0.5, rho1 = 5, rho3 = 5 },\n{ k = 1, alpha = 0.5, lambda = 0.5, rho1 = 5, rho3 = 5 },\n{ k = 1, alpha = 0.5, lambda = 0.5, rho1 = 5, rho3 = 5 },\n{ k = 1, alpha = 0.5, lambda = 0.5, rho1 = 5, rho3 = 5 }]",
        ) + "";
        let text = text.replace(
            "duration_s = 2.0",
            "duration_s = 2.0\nnot_before = 2026-12-14T08:00:00+01:00",
        );
        let s = parse(&text, Path::new("x.toml")).unwrap();
        // 2026-12-14T07:00:00Z (date -d 2026-12-14T07:00:00Z +%s → 1797231600).
        assert_eq!(s.not_before_unix_ms, 1_797_231_600_000);
        assert!(matches!(
            s.controllers[1].gains,
            Some(pb::controller_spec::Gains::FontsmSta(_))
        ));
        let missing = text.replace("rho3 = 5 },\n{", "},\n{");
        assert!(
            err(&missing).contains("controllers[1].joints[0]: missing field `rho3`"),
            "{}",
            err(&missing)
        );
    }

    #[test]
    fn a_sensor_is_located_by_its_span_not_by_a_line_that_starts_with_it() {
        // A multi-line name whose second line starts with "sensor", before the [sim] table.
        let text = PAPER
            .replace(
                "name = \"paper comparison\"",
                "name = \"\"\"paper comparison\nsensor noise\"\"\"",
            )
            .replace("sensor = \"hall\"", "sensor = \"halll\"");
        assert_eq!(
            err(&text),
            "x.toml:10: sim.sensor: unknown sensor 'halll' (ideal, hall)"
        );
        // An inline table: no line starts with the key at all.
        let text = PAPER.replace("[sim]\nsensor = \"hall\"", "sim = { sensor = \"halll\" }");
        assert_eq!(
            err(&text),
            "x.toml:8: sim.sensor: unknown sensor 'halll' (ideal, hall)"
        );
    }

    #[test]
    fn a_start_time_before_1970_is_reported_at_its_line() {
        let text = PAPER.replace(
            "duration_s = 2.0",
            "duration_s = 2.0\nnot_before = 1969-12-31T23:00:00Z",
        );
        assert_eq!(
            err(&text),
            "x.toml:7: not_before_unix_ms: must be ≥ 0 (0: as soon as possible)"
        );
    }
}
