//! Property tests: arbitrary well-typed client messages (random counts, NaN, infinities, huge
//! values, times out of order, random trajectory updates, random session ids) never panic, and a
//! rejected message changes nothing, on a Control stream and on a ControlBatch stream.
//!
//! "Changes nothing" is checked against a twin: a second session fed only the messages the first
//! accepted must give bit-identical answers, message for message, and at the end.

use std::sync::OnceLock;

use proptest::prelude::*;
use torqued::client::{preset_request, Client, ClientConfig, ControlStream};
use torqued::server;
use torqued::session::{Command, RejectionKind, Session, StateSample};
use torqued::wire::convert;
use torqued::wire::proto::v1 as pb;

const PERIOD_S: f64 = 1e-3;

/// A value a client might send, good or bad.
fn value() -> impl Strategy<Value = f64> {
    prop_oneof![
        6 => -1.0..1.0f64,
        1 => Just(f64::NAN),
        1 => Just(f64::INFINITY),
        1 => Just(f64::NEG_INFINITY),
        1 => Just(1e300),
        1 => any::<f64>(),
    ]
}

/// Joint vectors: mostly 4 long (the arm), sometimes any length up to 8.
fn joints() -> impl Strategy<Value = Vec<f64>> {
    prop_oneof![
        8 => proptest::collection::vec(-1.0..1.0f64, 4),
        2 => proptest::collection::vec(value(), 4),
        1 => proptest::collection::vec(value(), 0..8),
    ]
}

/// Time steps after the last accepted sample: mostly one period, sometimes a gap, backwards,
/// too close, not finite, or absurd.
fn dt() -> impl Strategy<Value = f64> {
    prop_oneof![
        10 => Just(PERIOD_S),
        2 => (2u32..5).prop_map(|k| f64::from(k) * PERIOD_S),
        1 => Just(0.0),
        1 => Just(-PERIOD_S),
        1 => Just(0.1 * PERIOD_S),
        1 => Just(5.0),
        1 => Just(f64::NAN),
        1 => any::<f64>(),
    ]
}

fn trajectory() -> impl Strategy<Value = pb::Trajectory> {
    let sine =
        proptest::collection::vec((value(), value(), value(), value()), 0..6).prop_map(|js| {
            pb::trajectory::Kind::Sinusoid(pb::Sinusoid {
                joints: js
                    .into_iter()
                    .map(|(a, f, p, o)| pb::SineJoint {
                        amplitude_rad: a * 0.5,
                        frequency_hz: f.abs(),
                        phase_rad: p,
                        offset_rad: o * 0.2,
                    })
                    .collect(),
            })
        });
    let points = proptest::collection::vec((value(), joints()), 0..4).prop_map(|ps| {
        pb::trajectory::Kind::Waypoints(pb::Waypoints {
            points: ps
                .into_iter()
                .map(|(t, q)| pb::Waypoint {
                    t_s: t.abs() * 2.0,
                    q_rad: q,
                    qd_rad_s: vec![],
                    qdd_rad_s2: vec![],
                })
                .collect(),
        })
    });
    let jerk = (joints(), joints(), value(), value()).prop_map(|(from, to, start, dur)| {
        pb::trajectory::Kind::MinimumJerk(pb::MinimumJerk {
            from_rad: from,
            to_rad: to,
            start_s: start,
            duration_s: dur.abs() * 3.0,
        })
    });
    prop_oneof![
        sine,
        points,
        jerk,
        Just(pb::trajectory::Kind::Sinusoid(pb::Sinusoid::default()))
    ]
    .prop_map(|k| pb::Trajectory { kind: Some(k) })
}

/// A client message, with the time step still to be added to the last accepted time.
#[derive(Debug, Clone)]
enum Msg {
    State { dt: f64, q: Vec<f64>, qd: Vec<f64> },
    Update(pb::TrajectoryUpdate),
}

fn msg() -> impl Strategy<Value = Msg> {
    let state = (dt(), joints(), joints()).prop_map(|(dt, q, qd)| Msg::State { dt, q, qd });
    let update = (prop::option::of(trajectory()), -1i32..4, value(), value()).prop_map(
        |(t, mode, at, blend)| {
            Msg::Update(pb::TrajectoryUpdate {
                trajectory: t,
                mode,
                splice_at_s: at.abs(),
                blend_s: blend.abs(),
            })
        },
    );
    prop_oneof![8 => state, 1 => update]
}

fn local_session() -> Session {
    let cfg = convert::session_config(&preset_request("paper-sim")).unwrap();
    Session::new(cfg).unwrap().0
}

/// What a session answered to a message: a torque (as the proto would carry it), a refusal, or
/// nothing (an accepted update).
#[derive(Debug, Clone, PartialEq)]
enum Answer {
    Torque(pb::TorqueCommand),
    Refused,
    /// The controller's torque came out non-finite: the session stopped for good.
    Faulted,
    Accepted,
}

fn apply(s: &mut Session, m: &Msg, t: f64, seq: u64) -> Answer {
    match m {
        Msg::State { q, qd, .. } => {
            let mut cmd = Command::default();
            let sample = StateSample {
                seq,
                t_s: t,
                q_rad: q,
                qd_rad_s: qd,
                restart: false,
            };
            match s.step(&sample, &mut cmd) {
                Ok(()) => Answer::Torque(convert::torque(&cmd, s.dof())),
                Err(r) if r.kind == RejectionKind::Faulted => Answer::Faulted,
                Err(_) => Answer::Refused,
            }
        }
        Msg::Update(u) => {
            let accepted = convert::trajectory(u.trajectory.as_ref(), "trajectory")
                .and_then(|t| convert::update_mode(u).map(|m| (t, m)))
                .ok()
                .is_some_and(|(t, mode)| s.update_trajectory(t, mode).is_ok());
            if accepted {
                Answer::Accepted
            } else {
                Answer::Refused
            }
        }
    }
}

fn finite_bits(t: &pb::TorqueCommand) -> Vec<u64> {
    t.tau_nm.iter().map(|x| x.to_bits()).collect()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn rejected_messages_change_nothing(msgs in proptest::collection::vec(msg(), 1..40)) {
        let mut a = local_session();
        let mut twin = local_session();
        let mut last_t = 0.0f64;
        let mut started = false;
        for (seq, m) in msgs.iter().enumerate() {
            let t = match m {
                Msg::State { dt, .. } if started => last_t + dt,
                Msg::State { dt, .. } => dt.abs().min(1.0),
                Msg::Update(_) => last_t,
            };
            let got = apply(&mut a, m, t, seq as u64);
            if let Answer::Torque(tc) = &got {
                prop_assert!(tc.tau_nm.iter().all(|x| x.is_finite()), "non-finite torque {tc:?}");
                last_t = t;
                started = true;
            }
            if got != Answer::Refused {
                let twin_got = apply(&mut twin, m, t, seq as u64);
                prop_assert_eq!(&twin_got, &got);
            }
        }
        // Both continue identically.
        let next = Msg::State { dt: 0.0, q: vec![0.1; 4], qd: vec![0.0; 4] };
        let t = if started { last_t + PERIOD_S } else { 0.0 };
        let (x, y) = (apply(&mut a, &next, t, 999), apply(&mut twin, &next, t, 999));
        match (&x, &y) {
            (Answer::Torque(p), Answer::Torque(q)) => prop_assert_eq!(finite_bits(p), finite_bits(q)),
            // A faulted session stays faulted, and so does its twin.
            (Answer::Faulted, Answer::Faulted) => {}
            _ => prop_assert!(false, "a good sample was refused: {x:?} / {y:?}"),
        }
    }
}

/// One server for the whole file, on its own runtime thread.
fn server() -> &'static (tokio::runtime::Runtime, String) {
    static SERVER: OnceLock<(tokio::runtime::Runtime, String)> = OnceLock::new();
    SERVER.get_or_init(|| {
        let rt = tokio::runtime::Runtime::new().unwrap();
        let addr = rt.block_on(async {
            let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
            let options = server::ServeOptions {
                limits: server::Limits {
                    max_sessions: 1000,
                    max_sessions_per_principal: 1000,
                    ..Default::default()
                },
                ..Default::default()
            };
            tokio::spawn(server::serve_on(listener, options, std::future::pending()));
            addr
        });
        (rt, format!("http://{addr}"))
    })
}

/// The next server message that is not a trajectory-end notice (the local twin does not report
/// those as messages).
async fn next_reply(stream: &mut ControlStream) -> pb::control_response::Msg {
    loop {
        match stream.next().await.unwrap().expect("the stream stays open") {
            pb::control_response::Msg::Event(e)
                if e.kind == pb::EventKind::TrajectoryEnd as i32 =>
            {
                continue
            }
            other => return other,
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// The same random messages through a live server give the local session's answers, and a
    /// stream of garbage never takes the server down.
    #[test]
    fn a_live_session_answers_like_the_local_one(
        msgs in proptest::collection::vec(msg(), 1..30),
        ids in proptest::collection::vec("[0-9a-f]{0,40}", 1..4),
    ) {
        let (rt, url) = server();
        rt.block_on(async {
            let mut client = Client::connect(&ClientConfig::plaintext(url.clone())).await.unwrap();
            for id in &ids {
                let code = client.get_session(id).await.unwrap_err().code();
                prop_assert_eq!(code, tonic::Code::NotFound, "GetSession({})", id);
                let code = client.close_session(id).await.unwrap_err().code();
                prop_assert_eq!(code, tonic::Code::NotFound, "CloseSession({})", id);
            }
            let id = client.create_session(preset_request("paper-sim")).await.unwrap().session.unwrap().id;
            let mut stream = client.open(&id).await.unwrap();
            let mut local = local_session();
            let mut last_t = 0.0f64;
            let mut started = false;
            for (seq, m) in msgs.iter().enumerate() {
                let t = match m {
                    Msg::State { dt, .. } if started => last_t + dt,
                    Msg::State { dt, .. } => dt.abs().min(1.0),
                    Msg::Update(_) => last_t,
                };
                let want = match apply(&mut local, m, t, seq as u64) {
                    // Over the wire a fault is a refusal (its reason says faulted).
                    Answer::Faulted => Answer::Refused,
                    a => a,
                };
                match m {
                    Msg::Update(u) => {
                        stream.update_trajectory(u.clone()).await.unwrap();
                        if want == Answer::Refused {
                            let got = next_reply(&mut stream).await;
                            let pb::control_response::Msg::Event(e) = &got else {
                                return Err(TestCaseError::fail(format!("expected a rejection, got {got:?}")));
                            };
                            prop_assert_eq!(e.kind, pb::EventKind::UpdateRejected as i32);
                        }
                        // An accepted update is silent: a wrong refusal would show as an
                        // unexpected event in place of the next sample's answer.
                    }
                    Msg::State { q, qd, .. } => {
                        stream.send_state(seq as u64, t, q, qd).await.unwrap();
                        let got = match next_reply(&mut stream).await {
                            pb::control_response::Msg::Torque(tc) => Answer::Torque(tc),
                            pb::control_response::Msg::Event(e)
                                if e.kind == pb::EventKind::SampleRejected as i32 =>
                            {
                                prop_assert_eq!(e.seq, seq as u64);
                                Answer::Refused
                            }
                            other => {
                                return Err(TestCaseError::fail(format!("unexpected {other:?}")))
                            }
                        };
                        prop_assert_eq!(&got, &want, "message {} {:?}", seq, m);
                        if let Answer::Torque(_) = got {
                            last_t = t;
                            started = true;
                        }
                    }
                }
            }
            client.close_session(&id).await.unwrap();
            Ok(())
        })?;
    }
}

/// Sessions on each ControlBatch stream of the batch property; indexes up to two past them are
/// drawn too (samples and updates naming no session of the stream).
const BATCH_SESSIONS: u32 = 3;

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, ..ProptestConfig::default() })]

    /// Random ticks of random messages for random sessions of a ControlBatch stream (some naming
    /// none of them) give, sample for sample, what a local twin of each session answers; a
    /// refusal in a batch changes nothing for the others.
    #[test]
    fn a_live_batch_answers_like_a_local_session_per_arm(
        ticks in proptest::collection::vec(
            proptest::collection::vec((0..BATCH_SESSIONS + 2, msg()), 0..6),
            1..15,
        ),
    ) {
        let (rt, url) = server();
        rt.block_on(async {
            let mut client = Client::connect(&ClientConfig::plaintext(url.clone())).await.unwrap();
            let mut ids = Vec::new();
            for _ in 0..BATCH_SESSIONS {
                ids.push(client.create_session(preset_request("paper-sim")).await.unwrap().session.unwrap().id);
            }
            let mut stream = client.open_batch(&ids).await.unwrap();
            let mut local: Vec<Session> = (0..BATCH_SESSIONS).map(|_| local_session()).collect();
            let mut last_t = vec![0.0f64; BATCH_SESSIONS as usize];
            let mut started = vec![false; BATCH_SESSIONS as usize];
            let mut seq = 0u64;
            for tick in &ticks {
                let mut samples = Vec::new();
                let mut want = Vec::new();
                // Updates go to the server at once, ahead of the tick's samples (sent together at
                // its end), so the local twin applies them first too, each kind in its order.
                let updates = tick.iter().filter(|(_, m)| matches!(m, Msg::Update(_)));
                let states = tick.iter().filter(|(_, m)| !matches!(m, Msg::Update(_)));
                for (i, m) in updates.chain(states) {
                    let known = *i < BATCH_SESSIONS;
                    let s = *i as usize;
                    match m {
                        Msg::Update(u) => {
                            // Sent at once, ahead of this tick's samples; a refusal is answered
                            // with a batch of its own.
                            let accepted = known && apply(&mut local[s], m, last_t[s], 0) == Answer::Accepted;
                            stream.update_trajectory(*i, u.clone()).await.unwrap();
                            if !accepted {
                                let replies = stream.next().await.unwrap().expect("open");
                                prop_assert_eq!(replies.len(), 1);
                                let Some(pb::batch_reply::Reply::Event(e)) = &replies[0].reply else {
                                    return Err(TestCaseError::fail(format!("expected a rejection, got {replies:?}")));
                                };
                                prop_assert_eq!(e.kind, pb::EventKind::UpdateRejected as i32);
                            }
                        }
                        Msg::State { dt, q, qd } => {
                            let t = if known && started[s] { last_t[s] + dt } else { dt.abs().min(1.0) };
                            let answer = if known {
                                match apply(&mut local[s], m, t, seq) {
                                    Answer::Faulted => Answer::Refused,
                                    a => a,
                                }
                            } else {
                                Answer::Refused
                            };
                            if let Answer::Torque(_) = answer {
                                last_t[s] = t;
                                started[s] = true;
                            }
                            samples.push(pb::BatchSample {
                                session: *i,
                                state: Some(pb::StateSample {
                                    seq,
                                    t_s: t,
                                    q_rad: q.clone(),
                                    qd_rad_s: qd.clone(),
                                    restart: false,
                                }),
                            });
                            want.push((*i, seq, answer));
                            seq += 1;
                        }
                    }
                }
                let replies = stream.step(samples).await.unwrap();
                let got: Vec<_> = replies
                    .iter()
                    .filter_map(|r| match &r.reply {
                        Some(pb::batch_reply::Reply::Torque(t)) => Some((r.session, t.seq, Answer::Torque(t.clone()))),
                        Some(pb::batch_reply::Reply::Event(e)) if e.kind == pb::EventKind::SampleRejected as i32 => {
                            Some((r.session, e.seq, Answer::Refused))
                        }
                        // Trajectory ends: the local twin does not report those as messages.
                        _ => None,
                    })
                    .collect();
                prop_assert_eq!(&got, &want, "tick {:?}", tick);
            }
            drop(stream);
            for id in &ids {
                client.close_session(id).await.unwrap();
            }
            Ok(())
        })?;
    }
}
