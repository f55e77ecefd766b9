//! A run's time series on disk: one small binary file per run (f32, row-major), referenced from
//! the database, and its CSV form for export.
//!
//! Layout (little-endian): `b"TQSR"`, version `u16` = 1, dof `u16`, rows `u32`, period `f64`,
//! then `rows × (1 + 5·dof + 6)` f32: t_s; per joint q_d, q, q_meas, tau_nm, s (joint-major:
//! all of joint 0, then joint 1, …); the reference's terminal point x, y, z and the arm's (m).
//! f32 keeps 7 digits: 1e-7 rad on a 1 rad joint, well under any figure the report shows (the
//! metrics are computed from the f64 recording before it is stored). A 10 s run at 1 kHz on 4
//! joints is 1.1 MB.

use std::io::{Read, Write};
use std::path::Path;

use crate::closed_loop::Recording;
use crate::model::MAX_JOINTS;

const MAGIC: &[u8; 4] = b"TQSR";
const VERSION: u16 = 1;
const PER_JOINT: [&str; 5] = ["q_d", "q", "q_meas", "tau_nm", "s"];

/// A series file that cannot be read.
#[derive(Debug, thiserror::Error)]
pub enum SeriesError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a time series file ({reason})")]
    Format { path: String, reason: String },
    #[error("CSV line {line}: {reason}")]
    Csv { line: usize, reason: String },
}

fn columns(dof: usize) -> usize {
    1 + PER_JOINT.len() * dof + 6
}

/// The CSV header: `t_s,q_d_0,q_0,…,tip_d_x_m,…,tip_z_m`.
pub fn header(dof: usize) -> String {
    let mut h = vec!["t_s".to_string()];
    for j in 0..dof {
        for c in PER_JOINT {
            h.push(format!("{c}_{j}"));
        }
    }
    for p in ["tip_d", "tip"] {
        for a in ["x", "y", "z"] {
            h.push(format!("{p}_{a}_m"));
        }
    }
    h.join(",")
}

fn row(rec: &Recording, k: usize, out: &mut Vec<f64>) {
    out.clear();
    out.push(rec.t_s[k]);
    for j in 0..rec.dof {
        out.extend([
            rec.q_d[k][j],
            rec.q[k][j],
            rec.q_meas[k][j],
            rec.tau_nm[k][j],
            rec.s[k][j],
        ]);
    }
    out.extend(rec.tip_d_m[k]);
    out.extend(rec.tip_m[k]);
}

/// Writes `rec` to `path` (through a temporary file, renamed once synced: a crash leaves the old
/// file or the new one, never half of one).
pub fn write(path: &Path, rec: &Recording) -> Result<(), SeriesError> {
    let io = |source| SeriesError::Io {
        path: path.display().to_string(),
        source,
    };
    let buf = encode(rec);
    let tmp = path.with_extension("tmp");
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(&buf).map_err(io)?;
    f.sync_all().map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// `rec` in the file layout above.
pub fn encode(rec: &Recording) -> Vec<u8> {
    let rows = rec.t_s.len();
    let mut buf = Vec::with_capacity(20 + rows * columns(rec.dof) * 4);
    buf.extend_from_slice(MAGIC);
    buf.extend_from_slice(&VERSION.to_le_bytes());
    buf.extend_from_slice(&(rec.dof as u16).to_le_bytes());
    buf.extend_from_slice(&(rows as u32).to_le_bytes());
    buf.extend_from_slice(&rec.period_s.to_le_bytes());
    let mut r = Vec::new();
    for k in 0..rows {
        row(rec, k, &mut r);
        for v in &r {
            buf.extend_from_slice(&(*v as f32).to_le_bytes());
        }
    }
    buf
}

/// Reads a series file back (gains-side fields the file does not hold — k*, clipping — are
/// zero/false).
pub fn read(path: &Path) -> Result<Recording, SeriesError> {
    let p = path.display().to_string();
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .map_err(|source| SeriesError::Io {
            path: p.clone(),
            source,
        })?;
    decode(&bytes, &p)
}

/// Parses the file layout above; `what` names the bytes in errors.
pub fn decode(bytes: &[u8], what: &str) -> Result<Recording, SeriesError> {
    let bad = |reason: &str| SeriesError::Format {
        path: what.to_string(),
        reason: reason.into(),
    };
    if bytes.len() < 20 || &bytes[..4] != MAGIC {
        return Err(bad("no TQSR header"));
    }
    let u16_at = |i: usize| u16::from_le_bytes([bytes[i], bytes[i + 1]]);
    if u16_at(4) != VERSION {
        return Err(bad("unknown version"));
    }
    let dof = usize::from(u16_at(6));
    if dof == 0 || dof > MAX_JOINTS {
        return Err(bad("joint count out of range"));
    }
    let rows = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    let mut period = [0u8; 8];
    period.copy_from_slice(&bytes[12..20]);
    let cols = columns(dof);
    if bytes.len() != 20 + rows * cols * 4 {
        return Err(bad("length does not match the header"));
    }
    let mut rec = empty(dof, f64::from_le_bytes(period), rows);
    let mut values = Vec::with_capacity(cols);
    for k in 0..rows {
        values.clear();
        for c in 0..cols {
            let i = 20 + (k * cols + c) * 4;
            let v = f32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
            values.push(f64::from(v));
        }
        push_row(&mut rec, &values);
    }
    Ok(rec)
}

fn empty(dof: usize, period_s: f64, rows: usize) -> Recording {
    Recording {
        dof,
        period_s,
        t_s: Vec::with_capacity(rows),
        q_d: Vec::with_capacity(rows),
        q: Vec::with_capacity(rows),
        q_meas: Vec::with_capacity(rows),
        tau_nm: Vec::with_capacity(rows),
        s: Vec::with_capacity(rows),
        k_star: Vec::with_capacity(rows),
        clipped: Vec::with_capacity(rows),
        tip_d_m: Vec::with_capacity(rows),
        tip_m: Vec::with_capacity(rows),
    }
}

fn push_row(rec: &mut Recording, v: &[f64]) {
    let n = rec.dof;
    rec.t_s.push(v[0]);
    let mut cols = [[0.0; MAX_JOINTS]; 5];
    for j in 0..n {
        for (c, col) in cols.iter_mut().enumerate() {
            col[j] = v[1 + j * PER_JOINT.len() + c];
        }
    }
    let [q_d, q, q_meas, tau, s] = cols;
    rec.q_d.push(q_d);
    rec.q.push(q);
    rec.q_meas.push(q_meas);
    rec.tau_nm.push(tau);
    rec.s.push(s);
    rec.k_star.push([0.0; MAX_JOINTS]);
    rec.clipped.push(false);
    let tip = 1 + PER_JOINT.len() * n;
    rec.tip_d_m.push([v[tip], v[tip + 1], v[tip + 2]]);
    rec.tip_m.push([v[tip + 3], v[tip + 4], v[tip + 5]]);
}

/// Writes `rec` as CSV (header line first) into `out`.
pub fn write_csv(rec: &Recording, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(out, "{}", header(rec.dof))?;
    let mut r = Vec::new();
    for k in 0..rec.t_s.len() {
        row(rec, k, &mut r);
        let line: Vec<String> = r.iter().map(|v| format!("{}", *v as f32)).collect();
        writeln!(out, "{}", line.join(","))?;
    }
    Ok(())
}

/// Parses what [`write_csv`] wrote (the period is taken from the first two samples).
pub fn read_csv(text: &str) -> Result<Recording, SeriesError> {
    let mut lines = text.lines();
    let head = lines.next().ok_or(SeriesError::Csv {
        line: 1,
        reason: "empty".into(),
    })?;
    let cols = head.split(',').count();
    let dof = (cols.saturating_sub(7)) / PER_JOINT.len();
    if dof == 0 || dof > MAX_JOINTS || head != header(dof) {
        return Err(SeriesError::Csv {
            line: 1,
            reason: "not a torqued series header".into(),
        });
    }
    let mut rec = empty(dof, 0.0, 0);
    let mut values = Vec::with_capacity(cols);
    for (i, line) in lines.enumerate() {
        values.clear();
        for cell in line.split(',') {
            values.push(cell.parse::<f64>().map_err(|e| SeriesError::Csv {
                line: i + 2,
                reason: format!("'{cell}': {e}"),
            })?);
        }
        if values.len() != cols {
            return Err(SeriesError::Csv {
                line: i + 2,
                reason: format!("{} values, the header has {cols}", values.len()),
            });
        }
        push_row(&mut rec, &values);
    }
    if rec.t_s.len() >= 2 {
        rec.period_s = rec.t_s[1] - rec.t_s[0];
    }
    Ok(rec)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recording() -> Recording {
        let mut rec = empty(2, 1e-3, 3);
        for k in 0..3 {
            let x = k as f64;
            let v: Vec<f64> = (0..columns(2))
                .map(|c| x * 1e-3 + c as f64 * 0.25)
                .collect();
            push_row(&mut rec, &v);
        }
        rec
    }

    #[test]
    fn the_binary_file_and_the_csv_give_back_the_same_samples() {
        let dir = std::env::temp_dir().join(format!("torqued-series-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.tqs");
        let rec = recording();
        write(&path, &rec).unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back.t_s.len(), 3);
        assert_eq!(back.period_s, 1e-3);
        for k in 0..3 {
            for j in 0..2 {
                assert!((back.tau_nm[k][j] - rec.tau_nm[k][j]).abs() < 1e-6);
                assert!((back.q_meas[k][j] - rec.q_meas[k][j]).abs() < 1e-6);
            }
            assert!((back.tip_m[k][2] - rec.tip_m[k][2]).abs() < 1e-6);
        }
        let mut csv = Vec::new();
        write_csv(&back, &mut csv).unwrap();
        let text = String::from_utf8(csv).unwrap();
        assert!(text.starts_with("t_s,q_d_0,q_0,q_meas_0,tau_nm_0,s_0,q_d_1,"));
        let again = read_csv(&text).unwrap();
        for k in 0..3 {
            for j in 0..2 {
                assert_eq!(again.q[k][j] as f32, back.q[k][j] as f32);
            }
        }
        assert!((again.period_s - 1e-3).abs() < 1e-9);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_truncated_file_is_refused() {
        let dir = std::env::temp_dir().join(format!("torqued-series-t-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("run.tqs");
        write(&path, &recording()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
        let e = read(&path).unwrap_err().to_string();
        assert!(e.contains("length does not match"), "{e}");
        let e = read_csv("t_s,q_d_0\n1,2\n").unwrap_err().to_string();
        assert!(e.starts_with("CSV line 1"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
