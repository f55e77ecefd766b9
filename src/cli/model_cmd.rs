//! `torqued model`: the model's dynamic terms at one state, in SI units.

use anyhow::{bail, Result};
use serde_json::json;
use torqued::dynamics::{self, Workspace};
use torqued::kinematics;

use super::ModelSource;

#[derive(clap::Args, Debug)]
pub struct ModelArgs {
    #[command(flatten)]
    source: ModelSource,
    /// Joint positions, rad, comma separated (one per joint).
    #[arg(
        long,
        value_delimiter = ',',
        allow_negative_numbers = true,
        required = true
    )]
    q: Vec<f64>,
    /// Joint velocities, rad/s (default 0).
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    qd: Option<Vec<f64>>,
    /// Joint accelerations, rad/s²; adds the rnea torque to the output.
    #[arg(long, value_delimiter = ',', allow_negative_numbers = true)]
    qdd: Option<Vec<f64>>,
    /// Print exactly one JSON object.
    #[arg(long)]
    json: bool,
}

fn check(flag: &str, v: &[f64], n: usize) -> Result<()> {
    if v.len() != n {
        bail!(
            "--{flag}: expected {n} values (one per joint), got {}",
            v.len()
        );
    }
    if let Some(j) = v.iter().position(|x| !x.is_finite()) {
        bail!(
            "--{flag}: value {} (joint {j}) is not a finite number",
            v[j]
        );
    }
    Ok(())
}

pub fn run(args: &ModelArgs) -> Result<()> {
    let arm = args.source.load()?;
    let n = arm.dof();
    let zeros = vec![0.0; n];
    let qd = args.qd.as_deref().unwrap_or(&zeros);
    check("q", &args.q, n)?;
    check("qd", qd, n)?;
    if let Some(qdd) = &args.qdd {
        check("qdd", qdd, n)?;
    }
    let mut ws = Workspace::new(&arm);
    let m = dynamics::crba(&arm, &mut ws, &args.q).to_rows();
    let (mut c, mut g, mut f) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    dynamics::bias(&arm, &mut ws, &args.q, qd, &mut c);
    dynamics::gravity(&arm, &mut ws, &args.q, &mut g);
    dynamics::friction_torque(&arm, qd, &mut f);
    let tip = kinematics::terminal_point(&arm, &mut ws, &args.q);
    let tau = args.qdd.as_ref().map(|qdd| {
        let mut tau = vec![0.0; n];
        dynamics::rnea(&arm, &mut ws, &args.q, qd, qdd, &mut tau);
        tau
    });
    if args.json {
        let mut out = json!({
            "M": m, "c": c, "g": g, "friction": f,
            "tip_m": [tip.x, tip.y, tip.z],
        });
        if let Some(tau) = tau {
            out["tau"] = json!(tau);
        }
        println!("{out}");
        return Ok(());
    }
    let row = |v: &[f64]| v.iter().map(|x| format!("{x:>12.6}")).collect::<String>();
    println!("model {} ({n} joints)", arm.name());
    println!("q [rad]          {}", row(&args.q));
    println!("qd [rad/s]       {}", row(qd));
    println!("M(q) [kg·m²]");
    for r in &m {
        println!("                 {}", row(r));
    }
    println!("c(q,qd) [N·m]    {}", row(&c));
    println!("g(q) [N·m]       {}", row(&g));
    println!("friction [N·m]   {}", row(&f));
    println!("terminal [m]     {}", row(&[tip.x, tip.y, tip.z]));
    if let Some(tau) = tau {
        println!("rnea tau [N·m]   {}", row(&tau));
    }
    Ok(())
}
