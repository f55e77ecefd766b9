//! Simulator tests: conservation of energy, determinism, friction behaviour, sensor models.

use torqued_core::dynamics::{self, Workspace};
use torqued_core::model::{ArmModel, Joint};
use torqued_core::sim::{Disturbance, Plant, PlantConfig, Sensor, SensorModel};

fn frictionless() -> ArmModel {
    let arm = ArmModel::paper_arm();
    let joints: Vec<Joint> = arm
        .joints()
        .iter()
        .cloned()
        .map(|mut j| {
            j.friction.coulomb_nm = 0.0;
            j.friction.viscous_nm_s_per_rad = 0.0;
            j
        })
        .collect();
    ArmModel::new("frictionless", joints, arm.gravity_m_s2(), *arm.tool()).unwrap()
}

#[test]
fn energy_is_conserved_without_friction_or_torque() {
    let mut plant = Plant::new(
        frictionless(),
        PlantConfig::default(),
        &[0.3, -0.8, 0.5, 1.0],
        &[0.5, 0.0, -1.0, 0.3],
    )
    .unwrap();
    let e0 = plant.energy_j();
    let mut worst: f64 = 0.0;
    let mut ke_scale: f64 = e0.abs();
    for k in 0..10_000 {
        plant.step(&[0.0; 4], &Disturbance::None).unwrap();
        if k % 10 == 0 {
            let e = plant.energy_j();
            worst = worst.max((e - e0).abs());
            ke_scale = ke_scale.max(e.abs());
        }
    }
    assert!((plant.t_s() - 10.0).abs() < 1e-9);
    // The arm swings through large motions: the relative drift is against |E0|.
    let rel = worst / e0.abs();
    assert!(
        rel < 1e-6,
        "relative energy drift {rel:e} over 10 s (E0 = {e0} J, scale {ke_scale})"
    );
}

#[test]
fn viscous_friction_only_removes_energy() {
    let arm = ArmModel::paper_arm();
    let mut plant = Plant::new(
        arm,
        PlantConfig::default(),
        &[0.3, -0.8, 0.5, 1.0],
        &[0.0; 4],
    )
    .unwrap();
    let mut last = plant.energy_j();
    for _ in 0..200 {
        for _ in 0..10 {
            plant.step(&[0.0; 4], &Disturbance::None).unwrap();
        }
        let e = plant.energy_j();
        assert!(e <= last + 1e-9, "energy rose from {last} to {e}");
        last = e;
    }
}

#[test]
fn the_same_inputs_give_bit_identical_outputs() {
    let run = || {
        let arm = ArmModel::paper_arm();
        let mut plant =
            Plant::new(arm.clone(), PlantConfig::default(), &[0.0; 4], &[0.0; 4]).unwrap();
        let mut sensor = Sensor::new(SensorModel::by_name("hall").unwrap(), 4, 1e-3, &[0.0; 4]);
        let dist = Disturbance::Sine {
            amplitude_nm: [0.3; 7],
            frequency_hz: 2.0,
        };
        let mut ws = Workspace::new(&arm);
        let (mut qm, mut qdm) = ([0.0; 7], [0.0; 7]);
        let mut trace = Vec::new();
        for k in 0..2000 {
            sensor.measure(plant.q(), plant.qd(), &mut qm, &mut qdm);
            // A gravity-compensated PD on the measurement.
            let mut g = [0.0; 4];
            dynamics::gravity(&arm, &mut ws, &qm[..4], &mut g);
            let t = k as f64 * 1e-3;
            let tau: Vec<f64> = (0..4)
                .map(|i| g[i] + 20.0 * ((t).sin() * 0.3 - qm[i]) - 2.0 * qdm[i])
                .collect();
            plant.step(&tau, &dist).unwrap();
            trace.extend_from_slice(plant.q());
            trace.extend_from_slice(&qdm[..4]);
        }
        trace
    };
    let (a, b) = (run(), run());
    assert_eq!(a.len(), b.len());
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
}

#[test]
fn coulomb_friction_holds_a_joint_against_a_small_torque_without_chatter() {
    // Gravity compensated, plus 0.5·fc on every joint: friction must hold the arm (up to the
    // documented creep of the smoothed model) and the velocity must stay smooth and tiny.
    let arm = ArmModel::paper_arm();
    let cfg = PlantConfig::default();
    let q0 = [0.2, -0.3, 0.4, 0.5];
    let mut plant = Plant::new(arm.clone(), cfg, &q0, &[0.0; 4]).unwrap();
    let mut ws = Workspace::new(&arm);
    let mut max_speed: f64 = 0.0;
    for _ in 0..2000 {
        let mut g = [0.0; 4];
        dynamics::gravity(&arm, &mut ws, plant.q(), &mut g);
        let tau: Vec<f64> = (0..4)
            .map(|i| g[i] + 0.5 * arm.joints()[i].friction.coulomb_nm)
            .collect();
        plant.step(&tau, &Disturbance::None).unwrap();
        max_speed = max_speed.max(plant.qd().iter().fold(0.0, |m, v| m.max(v.abs())));
    }
    // Creep bound: v_s·atanh(0.5) = 5.5 mrad/s, plus coupling transients.
    assert!(
        max_speed < 0.02,
        "joint speed {max_speed} rad/s under a sub-Coulomb torque"
    );
    let moved = plant
        .q()
        .iter()
        .zip(&q0)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(moved < 0.02, "moved {moved} rad in 2 s");
}

#[test]
fn too_narrow_a_coulomb_width_is_refused() {
    let cfg = PlantConfig {
        coulomb_smoothing_rad_s: 1e-5,
        ..PlantConfig::default()
    };
    let err = Plant::new(ArmModel::paper_arm(), cfg, &[0.0; 4], &[0.0; 4]).unwrap_err();
    assert!(err.to_string().contains("coulomb_smoothing_rad_s"), "{err}");
}

#[test]
fn hall_sensor_quantises_to_0_3_degrees_and_tracks_velocity() {
    let res = 0.3f64.to_radians();
    let mut sensor = Sensor::new(SensorModel::by_name("hall").unwrap(), 1, 1e-3, &[0.0]);
    let (mut qm, mut qdm) = ([0.0; 7], [0.0; 7]);
    let mut sq = 0.0;
    let mut count = 0;
    for k in 0..10_000 {
        let t = k as f64 * 1e-3;
        let (q, qd) = (0.5 * (1.5 * t).sin(), 0.75 * (1.5 * t).cos());
        sensor.measure(&[q], &[qd], &mut qm, &mut qdm);
        let steps = qm[0] / res;
        assert!((steps - steps.round()).abs() < 1e-9);
        assert!((qm[0] - q).abs() <= 0.5 * res + 1e-12);
        if t > 1.0 {
            sq += (qdm[0] - qd).powi(2);
            count += 1;
        }
    }
    let rms = (sq / count as f64).sqrt();
    // A backward difference of the quantised signal is ~1.2 rad/s RMS here (field notes).
    assert!(rms < 0.05, "velocity RMS error {rms} rad/s");
}

#[test]
fn model_mismatch_changes_the_plant_only() {
    use torqued_core::model::ModelScaling;
    let arm = ArmModel::paper_arm();
    let heavy = arm
        .scaled(&ModelScaling {
            mass: 1.2,
            inertia: 1.2,
            friction: 1.0,
        })
        .unwrap();
    let mut a = Plant::new(arm, PlantConfig::default(), &[0.0; 4], &[0.0; 4]).unwrap();
    let mut b = Plant::new(heavy, PlantConfig::default(), &[0.0; 4], &[0.0; 4]).unwrap();
    for _ in 0..100 {
        a.step(&[0.5; 4], &Disturbance::None).unwrap();
        b.step(&[0.5; 4], &Disturbance::None).unwrap();
    }
    assert_ne!(a.q(), b.q());
}
