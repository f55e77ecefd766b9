//! Proves that the per-step paths allocate nothing: a counting global allocator wraps the system
//! one, and each path runs between two readings of the counter. The count is per thread, so tests
//! running in parallel do not see each other's allocations.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    // Const-initialised: reading it never allocates.
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn count_one() {
    // try_with: the slot may be gone while a thread is being torn down.
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count_one();
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count_one();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocations_in(f: impl FnOnce()) -> usize {
    let before = ALLOCATIONS.with(Cell::get);
    f();
    ALLOCATIONS.with(Cell::get) - before
}

use torqued::dynamics::{self, Workspace};
use torqued::kinematics;
use torqued::model::{ArmModel, MAX_JOINTS};
use torqued::sim::{Disturbance, Plant, PlantConfig, Sensor, SensorModel};
use torqued::trajectory::{Case, RefSample, Trajectory, Waypoint, Waypoints};

#[test]
fn the_counter_sees_an_allocation() {
    let n = allocations_in(|| {
        std::hint::black_box(vec![1u8; 16]);
    });
    assert!(n >= 1, "the counting allocator missed a Vec");
}

#[test]
fn per_step_paths_do_not_allocate() {
    let arm = ArmModel::paper_arm();
    let mut ws = Workspace::new(&arm);
    let (q, qd, qdd) = (
        [0.1, 0.2, -0.3, 0.4],
        [1.0, -1.0, 0.5, 0.2],
        [0.3, 0.1, -0.2, 1.0],
    );
    let mut out = [0.0; 4];
    let mut jac = [[0.0; MAX_JOINTS]; 3];
    let n = allocations_in(|| {
        dynamics::rnea(&arm, &mut ws, &q, &qd, &qdd, &mut out);
        dynamics::gravity(&arm, &mut ws, &q, &mut out);
        dynamics::bias(&arm, &mut ws, &q, &qd, &mut out);
        dynamics::nonlinear_effects(&arm, &mut ws, &q, &qd, &mut out);
        let _ = dynamics::mass_and_nonlinear_effects(&arm, &mut ws, &q, &qd, &mut out);
        let _ = dynamics::crba(&arm, &mut ws, &q);
        dynamics::forward_dynamics(&arm, &mut ws, &q, &qd, &qdd, &mut out).unwrap();
        dynamics::friction_torque(&arm, &qd, &mut out);
        let _ = kinematics::terminal_point(&arm, &mut ws, &q);
        let _ = kinematics::terminal_jacobian(&arm, &mut ws, &q, &mut jac);
    });
    assert_eq!(n, 0, "dynamics and kinematics allocated {n} times");

    let case = Case::preset("paper-benchmark").unwrap();
    let wps = Trajectory::Waypoints(
        Waypoints::new(&[
            Waypoint {
                t_s: 0.0,
                q_rad: vec![0.0; 4],
                qd_rad_s: None,
                qdd_rad_s2: None,
            },
            Waypoint {
                t_s: 1.0,
                q_rad: vec![1.0; 4],
                qd_rad_s: None,
                qdd_rad_s2: None,
            },
            Waypoint {
                t_s: 2.0,
                q_rad: vec![0.0; 4],
                qd_rad_s: None,
                qdd_rad_s2: None,
            },
        ])
        .unwrap(),
    );
    let mut r = RefSample::default();
    let n = allocations_in(|| {
        for k in 0..100 {
            case.trajectory.sample(k as f64 * 0.03, &mut r);
            wps.sample(k as f64 * 0.03, &mut r);
        }
    });
    assert_eq!(n, 0, "trajectory sampling allocated {n} times");

    let mut plant = Plant::new(arm.clone(), PlantConfig::default(), &[0.0; 4], &[0.0; 4]).unwrap();
    let mut sensor = Sensor::new(SensorModel::by_name("hall").unwrap(), 4, 1e-3, &[0.0; 4]);
    let dist = Disturbance::Sine {
        amplitude_nm: [0.1; 7],
        frequency_hz: 1.0,
    };
    let (mut qm, mut qdm) = ([0.0; 7], [0.0; 7]);
    let n = allocations_in(|| {
        for _ in 0..100 {
            sensor.measure(plant.q(), plant.qd(), &mut qm, &mut qdm);
            plant.step(&[0.5, 20.0, 0.0, 0.0], &dist).unwrap();
        }
    });
    assert_eq!(n, 0, "the simulator step allocated {n} times");

    // The geared twin: armature, referred friction, the peak clamp, a fractional delay and the
    // drive's rpm velocity.
    let geared = ArmModel::paper_arm_geared();
    let cfg = PlantConfig {
        control_delay_periods: 2.5,
        ..PlantConfig::default()
    };
    let mut plant = Plant::new(geared.clone(), cfg, &[0.0; 4], &[0.0; 4]).unwrap();
    let mut sensor = Sensor::for_arm(
        SensorModel::by_name("drive-rpm").unwrap(),
        &geared,
        1e-3,
        &[0.0; 4],
    )
    .unwrap();
    let n = allocations_in(|| {
        for _ in 0..100 {
            sensor.measure(plant.q(), plant.qd(), &mut qm, &mut qdm);
            plant.step(&[0.5, 40.0, 0.0, 0.0], &dist).unwrap();
        }
    });
    assert_eq!(n, 0, "the geared simulator step allocated {n} times");
}

#[test]
fn a_controller_step_does_not_allocate_even_after_a_long_run() {
    use torqued::control::{
        ControlOutput, Controller, ControllerConfig, ControllerGains, ControllerKind,
    };
    let arm = ArmModel::paper_arm();
    let case = Case::preset("paper-benchmark").unwrap();
    for kind in ControllerKind::ALL {
        let gains = ControllerGains::preset(kind, "paper-sim").unwrap();
        let (mut ctl, _) = Controller::new(&arm, ControllerConfig::new(gains, 1e-3)).unwrap();
        let mut r = RefSample::default();
        let mut out = ControlOutput::default();
        let q = [0.1, -0.1, 0.05, 0.2];
        let n = allocations_in(|| {
            for k in 0..5_000 {
                case.trajectory.sample(k as f64 * 1e-3, &mut r);
                ctl.step(&r, &q, &[0.0; 4], &mut out);
            }
        });
        assert_eq!(n, 0, "{kind:?} allocated {n} times in 5000 steps");
    }
}

#[test]
fn a_session_step_does_not_allocate_through_a_splice_a_gap_and_restarts() {
    use torqued::control::{ControllerConfig, ControllerGains, ControllerKind};
    use torqued::session::{
        Command, Session, SessionConfig, StateSample, UpdateMode, VelocitySource,
    };
    let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
    let mut cfg = SessionConfig::new(
        ArmModel::paper_arm(),
        ControllerConfig::new(gains, 1e-3),
        VelocitySource::Estimate,
    );
    cfg.trajectory = Some(Case::preset("paper-benchmark").unwrap().trajectory);
    // From the state: each restart blends from the measured state into the reference.
    cfg.start = Some(torqued::session::Start::FromState);
    let (mut session, _) = Session::new(cfg).unwrap();
    // The update itself may allocate (it builds the splice); the samples after it must not.
    let next = Trajectory::min_jerk(&[0.1; 4], &[-0.1; 4], 0.0, 2.0).unwrap();
    session
        .update_trajectory(
            next,
            UpdateMode::Splice {
                at_s: 0.2,
                blend_s: 0.1,
            },
        )
        .unwrap();
    let mut cmd = Command::default();
    let n = allocations_in(|| {
        for k in 0..1000u64 {
            // Every 100th sample is missing: a gap of one period held over.
            if k % 100 == 99 {
                continue;
            }
            let t = k as f64 * 1e-3;
            let q = [0.05 * t, 0.0, -0.02 * t, 0.01];
            session
                .step(
                    &StateSample {
                        seq: k,
                        t_s: t,
                        q_rad: &q,
                        qd_rad_s: &[],
                        // A restart every 250 samples (an arm of the edge agent).
                        restart: k % 250 == 0,
                    },
                    &mut cmd,
                )
                .unwrap();
        }
    });
    assert_eq!(n, 0, "a session step allocated {n} times");
}

#[test]
fn a_safety_supervisor_cycle_does_not_allocate_through_misses_and_a_stop() {
    use torqued::safety::{Envelope, Input, Supervisor, TorqueSetpoint};
    let env = Envelope::uniform(4, 30.0, 3000.0, (-3.0, 3.0), 5.0);
    let mut s = Supervisor::new(env, 5, 0.002).unwrap();
    s.arm();
    let n = allocations_in(|| {
        for k in 0..2000u32 {
            let now_s = f64::from(k) * 0.002;
            // Every 7th cycle has no fresh command; the run ends in a stop (10 misses).
            let command = (k % 7 != 0 && k < 1990).then_some(TorqueSetpoint {
                deadline_s: now_s + 0.002,
                tau_nm: [f64::from(k % 50); 7],
            });
            let input = Input {
                now_s,
                q_rad: [0.1; 7],
                qd_rad_s: [0.0; 7],
                command,
                fault: None,
            };
            std::hint::black_box(s.step(&input));
        }
    });
    assert_eq!(n, 0, "a supervisor cycle allocated {n} times");
    assert!(
        matches!(s.state(), torqued::safety::SupervisorState::Stopped(_)),
        "the run ends stopped"
    );
}

#[test]
fn an_edge_agent_cycle_on_simulated_drives_does_not_allocate() {
    use std::sync::atomic::Ordering;
    use torqued::edge::bring_up::bring_up;
    use torqued::edge::bus::sim::{SimBus, SimClock};
    use torqued::edge::cycle::{answer, Cycle};
    use torqued::edge::cycle_config::CycleConfig;
    use torqued::edge::{Phase, Shared};
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/examples/edge-sim.toml");
    let c = torqued::edge::config::EdgeConfig::load(std::path::Path::new(path)).unwrap();
    let cfg = CycleConfig::from_edge(&c);
    let bus = SimBus::for_joints(
        ArmModel::paper_arm(),
        &cfg.joints,
        &[0.0; 4],
        cfg.period,
        SimClock::Virtual,
    )
    .unwrap();
    let h = cfg.period.as_secs_f64();
    let up = bring_up(bus, cfg, &mut |_, _| {}).unwrap();
    let shared = Shared::new();
    shared.link_up.store(true, Ordering::Release);
    let mut cycle = Cycle::new(up, shared.clone()).unwrap();
    let mut k = 0u64;
    let step = |cycle: &mut Cycle<SimBus>, k: &mut u64| {
        if let Some(s) = shared.latest_state() {
            // Holding torques the test plays as the server.
            answer(
                &shared,
                s.seq,
                s.t_s + 1.5 * h,
                [0.0, 20.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            );
        }
        cycle.step(*k as f64 * h);
        *k += 1;
    };
    shared.request_arm();
    for _ in 0..20 {
        step(&mut cycle, &mut k);
    }
    assert_eq!(cycle.phase(), Phase::Running);
    let n = allocations_in(|| {
        for _ in 0..2000 {
            step(&mut cycle, &mut k);
        }
    });
    assert_eq!(cycle.phase(), Phase::Running, "the run never stopped");
    assert_eq!(n, 0, "2000 agent cycles allocated {n} times");
}

/// The server's side of a Control and a ControlBatch stream, decode → reply → encode, reuses its
/// buffers from the second message on (`wire::stream_messages`); tonic and h2 around it are not
/// counted here.
#[test]
fn the_servers_stream_messages_do_not_allocate_once_warm() {
    use prost::Message;
    use torqued::session::Command;
    use torqued::wire::proto::v1 as pb;
    use torqued::wire::stream_messages::{
        BatchReplyOut, BatchRequestIn, BatchResponseOut, ControlRequestIn, ControlResponseOut,
        Replies, ReplyOut, TorqueOut,
    };

    let state = |seq: u64| pb::StateSample {
        seq,
        t_s: seq as f64 * 1e-3,
        q_rad: vec![0.1, 0.2, 0.3, 0.4],
        qd_rad_s: vec![0.0, 0.1, 0.0, -0.1],
        restart: false,
    };
    let control = pb::ControlRequest {
        msg: Some(pb::control_request::Msg::State(state(7))),
    }
    .encode_to_vec();
    let batch = pb::BatchRequest {
        msg: Some(pb::batch_request::Msg::Samples(pb::SampleBatch {
            samples: (0..50)
                .map(|i| pb::BatchSample {
                    session: i,
                    state: Some(state(u64::from(i))),
                })
                .collect(),
        })),
    }
    .encode_to_vec();
    let mut out = Vec::with_capacity(1 << 16);
    let mut cmd = Command::default();
    let mut one_of_each = |out: &mut Vec<u8>| {
        out.clear();
        let request = ControlRequestIn::decode(control.as_slice()).unwrap();
        if let Some(pb::control_request::Msg::State(s)) = &request.0.msg {
            cmd.seq = s.seq;
        }
        ControlResponseOut::Torque(TorqueOut::new(&cmd, 4))
            .encode(out)
            .unwrap();
        drop(request);
        let request = BatchRequestIn::decode(batch.as_slice()).unwrap();
        let mut replies = Replies::new();
        if let Some(pb::batch_request::Msg::Samples(b)) = &request.0.msg {
            for s in &b.samples {
                replies.push(BatchReplyOut {
                    session: s.session,
                    reply: ReplyOut::Torque(TorqueOut::new(&cmd, 4)),
                });
            }
        }
        BatchResponseOut::Replies(replies).encode(out).unwrap();
    };
    one_of_each(&mut out);
    one_of_each(&mut out);
    let n = allocations_in(|| {
        for _ in 0..100 {
            one_of_each(&mut out);
        }
    });
    assert_eq!(n, 0, "100 messages of each kind allocated {n} times");
    // The replies are what a client reads back.
    let replies = pb::BatchResponse::decode(
        &out[ControlResponseOut::Torque(TorqueOut::new(&cmd, 4)).encoded_len()..],
    )
    .unwrap();
    let Some(pb::batch_response::Msg::Replies(r)) = replies.msg else {
        panic!("not a reply batch: {replies:?}");
    };
    assert_eq!(r.replies.len(), 50);
}

/// The framed Control stream's transport work per sample (read a frame, decode the request,
/// write the torque's frame) allocates nothing once its buffers have grown.
#[test]
fn a_framed_streams_reads_and_writes_do_not_allocate_once_warm() {
    use prost::Message;
    use torqued::session::Command;
    use torqued::wire::frames::{push_frame, write_frames, FrameReader, Kind, MAGIC};
    use torqued::wire::proto::v1 as pb;
    use torqued::wire::stream_messages::{ControlRequestIn, ControlResponseOut, TorqueOut};

    let mut bytes = MAGIC.to_vec();
    for seq in 0..110u64 {
        let request = pb::ControlRequest {
            msg: Some(pb::control_request::Msg::State(pb::StateSample {
                seq,
                t_s: seq as f64 * 1e-3,
                q_rad: vec![0.1, 0.2, 0.3, 0.4],
                qd_rad_s: vec![0.0, 0.1, 0.0, -0.1],
                restart: false,
            })),
        };
        push_frame(&mut bytes, Kind::Request, &request);
    }
    let mut reader = FrameReader::new(std::io::Cursor::new(bytes));
    reader.read_magic().unwrap();
    let mut out = Vec::with_capacity(1024);
    let mut sink = Vec::with_capacity(1 << 16);
    let mut cmd = Command::default();
    let mut one = |reader: &mut FrameReader<std::io::Cursor<Vec<u8>>>| {
        let (kind, body) = reader.next(1 << 20).unwrap();
        assert_eq!(kind, Kind::Request);
        let request = ControlRequestIn::decode(body).unwrap();
        if let Some(pb::control_request::Msg::State(s)) = &request.0.msg {
            cmd.seq = s.seq;
        }
        push_frame(
            &mut out,
            Kind::Response,
            &ControlResponseOut::Torque(TorqueOut::new(&cmd, 4)),
        );
        write_frames(&mut sink, &mut out).unwrap();
    };
    for _ in 0..10 {
        one(&mut reader);
    }
    let n = allocations_in(|| {
        for _ in 0..100 {
            one(&mut reader);
        }
    });
    assert_eq!(n, 0, "100 framed samples allocated {n} times");
    // What was written is what a client reads: 110 torques, the last for seq 109.
    let mut replies = FrameReader::new(std::io::Cursor::new(sink));
    let mut last = None;
    while let Ok((kind, body)) = replies.next(1 << 20) {
        assert_eq!(kind, Kind::Response);
        last = Some(pb::ControlResponse::decode(body).unwrap());
    }
    let Some(pb::ControlResponse {
        msg: Some(pb::control_response::Msg::Torque(t)),
    }) = last
    else {
        panic!("no torque came last: {last:?}");
    };
    assert_eq!(t.seq, 109);
}
