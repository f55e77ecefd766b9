//! Experiments: a durable queue of controller comparisons on the simulated arm or a real one,
//! their stored results and the paper's tables.
//!
//! - [`arm_run`]: a real arm's samples (from its edge agent) made into a recording;
//! - [`plan`]: a spec checked (errors name the field) and turned into runs;
//! - [`spec_file`]: the same spec as a TOML file (errors with file:line);
//! - [`store`]: the queue, runs and series behind one trait — SQLite (WAL, recovery after a
//!   crash) or PostgreSQL (replicas, `SKIP LOCKED` claims, leases);
//! - [`series`]: one run's time series in a compact binary layout, and its CSV;
//! - [`runner`]: one experiment, run (blocking);
//! - [`scheduler`]: the worker pool and the change announcements;
//! - [`tune_job`]: a tuning job (`spec.tune`), its candidates scored by any worker of any replica.
//!
//! Runs on a real arm are dispatched by `service::agents` (the `AgentService` its edge agent
//! connects to), one at a time per arm.

pub mod arm_run;
pub mod arm_worker;
pub mod plan;
pub mod runner;
pub mod scheduler;
pub mod series;
pub mod spec_file;
pub mod store;
pub mod tune_job;

use crate::figures::Figures;
use crate::wire::convert;
use crate::wire::proto::v1 as pb;

use store::{RunRow, StoreError};

/// A stored run as its message.
pub fn run_result(spec: &pb::ExperimentSpec, row: &RunRow) -> Result<pb::RunResult, StoreError> {
    let m: Figures = serde_json::from_str(&row.metrics_json)
        .map_err(|e| StoreError::Corrupt(format!("run {}: metrics: {e}", row.index)))?;
    let kind = spec
        .controllers
        .get(row.controller as usize)
        .map_or(0, |c| c.kind);
    Ok(pb::RunResult {
        index: row.index,
        controller: row.controller,
        kind,
        repetition: row.repetition,
        metrics: Some(metrics_to_proto(&m)),
        warnings: row.warnings.clone(),
        ..Default::default()
    })
}

/// A run's figures as their message.
pub fn metrics_to_proto(m: &Figures) -> pb::RunMetrics {
    let t = m.terminal_rmse_mm;
    pb::RunMetrics {
        convergence_s: m.convergence_s.iter().map(|c| c.unwrap_or(-1.0)).collect(),
        chattering_nm: m.chattering_nm.clone(),
        chattering_after_1s_nm: m.chattering_after_1s_nm.clone(),
        joint_rmse_deg: m.joint_rmse_deg.clone(),
        terminal_rmse_mm: vec![t.x, t.y, t.z, t.distance],
        max_abs_torque_nm: m.max_abs_torque_nm.clone(),
        torque_squared_integral_nm2_s: m.torque_squared_integral_nm2_s.clone(),
    }
}

/// The inverse of [`run_result`]'s metrics (for reports built from the API's answers).
pub fn metrics_of(m: &pb::RunMetrics) -> Figures {
    let t = |i: usize| m.terminal_rmse_mm.get(i).copied().unwrap_or(f64::NAN);
    Figures {
        convergence_s: m
            .convergence_s
            .iter()
            .map(|c| (*c >= 0.0).then_some(*c))
            .collect(),
        chattering_nm: m.chattering_nm.clone(),
        chattering_after_1s_nm: m.chattering_after_1s_nm.clone(),
        joint_rmse_deg: m.joint_rmse_deg.clone(),
        terminal_rmse_mm: crate::figures::TerminalRmse {
            x: t(0),
            y: t(1),
            z: t(2),
            distance: t(3),
        },
        max_abs_torque_nm: m.max_abs_torque_nm.clone(),
        torque_squared_integral_nm2_s: m.torque_squared_integral_nm2_s.clone(),
    }
}

/// A controller's column heading: its kind as the paper writes it, numbered when a kind appears
/// more than once.
pub fn column_labels(spec: &pb::ExperimentSpec) -> Vec<String> {
    let label = |k: i32| match pb::ControllerKind::try_from(k) {
        Ok(pb::ControllerKind::Fontsm) => "FONTSM",
        Ok(pb::ControllerKind::FontsmSta) => "FONTSM-STA",
        Ok(pb::ControllerKind::DfontsmSta) => "DFONTSM-STA",
        _ => "?",
    };
    let kinds: Vec<i32> = spec.controllers.iter().map(|c| c.kind).collect();
    kinds
        .iter()
        .enumerate()
        .map(|(i, k)| {
            if kinds.iter().filter(|x| *x == k).count() > 1 {
                format!("{} #{}", label(*k), i + 1)
            } else {
                label(*k).to_string()
            }
        })
        .collect()
}

/// The paper's three tables (Tables 7–9 layout): convergence time, chattering index and terminal
/// RMSE, one column per controller, each cell the mean over the controller's repetitions
/// ("never" if a repetition never settled).
pub fn tables(spec: &pb::ExperimentSpec, runs: &[pb::RunResult]) -> Vec<pb::Table> {
    let columns = column_labels(spec);
    let dof = runs
        .iter()
        .filter_map(|r| r.metrics.as_ref())
        .map(|m| m.convergence_s.len())
        .max()
        .unwrap_or(0);
    let of = |c: usize| -> Vec<&pb::RunMetrics> {
        runs.iter()
            .filter(|r| r.controller as usize == c)
            .filter_map(|r| r.metrics.as_ref())
            .collect()
    };
    let mean = |ms: &[&pb::RunMetrics], get: &dyn Fn(&pb::RunMetrics) -> f64, digits: usize| {
        if ms.is_empty() {
            return "-".to_string();
        }
        let vals: Vec<f64> = ms.iter().map(|m| get(m)).collect();
        if vals.iter().any(|v| *v < 0.0) {
            return "never".to_string();
        }
        format!("{:.digits$}", vals.iter().sum::<f64>() / vals.len() as f64)
    };
    let table =
        |title: &str, names: Vec<String>, get: &dyn Fn(&pb::RunMetrics, usize) -> f64, digits| {
            let rows = names
                .into_iter()
                .enumerate()
                .map(|(i, name)| pb::TableRow {
                    name,
                    cells: (0..columns.len())
                        .map(|c| mean(&of(c), &|m| get(m, i), digits))
                        .collect(),
                })
                .collect();
            pb::Table {
                title: title.into(),
                columns: columns.clone(),
                rows,
            }
        };
    let joints: Vec<String> = (1..=dof).map(|j| format!("Joint {j}")).collect();
    let at = |v: &[f64], i: usize| v.get(i).copied().unwrap_or(f64::NAN);
    vec![
        table(
            "Convergence time (s)",
            joints.clone(),
            &|m, i| at(&m.convergence_s, i),
            3,
        ),
        table(
            "Chattering index |tau|max (N·m)",
            joints,
            &|m, i| at(&m.chattering_nm, i),
            4,
        ),
        table(
            "Terminal RMSE (mm)",
            ["x", "y", "z", "distance"].map(String::from).to_vec(),
            &|m, i| at(&m.terminal_rmse_mm, i),
            4,
        ),
    ]
}

/// A table as fixed-width text.
pub fn render_table(t: &pb::Table) -> String {
    use std::fmt::Write as _;
    let width = t
        .columns
        .iter()
        .map(String::len)
        .chain(t.rows.iter().flat_map(|r| r.cells.iter().map(String::len)))
        .max()
        .unwrap_or(8)
        + 2;
    let mut out = String::new();
    let _ = writeln!(out, "{}", t.title);
    let _ = write!(out, "{:<12}", "");
    for c in &t.columns {
        let _ = write!(out, "{c:>width$}");
    }
    out.push('\n');
    for r in &t.rows {
        let _ = write!(out, "{:<12}", r.name);
        for c in &r.cells {
            let _ = write!(out, "{c:>width$}");
        }
        out.push('\n');
    }
    out
}

/// The proto kind of a core kind (for clients that build specs).
pub fn kind(k: crate::control::ControllerKind) -> i32 {
    convert::kind_to_proto(k) as i32
}
