//! The framed Control stream on the server's Unix socket (`torqued::client::frames`): its
//! torques against a gRPC Control stream's on the same socket, bit for bit (the Control stream
//! is itself checked against a local `Session` in `grpc_service`); each way to get it wrong
//! refused with the code and the part at fault, changing nothing; a closed session and a
//! stopping server end it as they end a Control stream.

use std::io::Write;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::time::Duration;

use prost::Message;
use tonic::Code;
use torqued::client::frames::{FramedBatch, FramedError, FramedStream};
use torqued::client::{preset_request, Client, ClientConfig, ControlStream, Reply};
use torqued::server::listener::ListenAddr;
use torqued::server::{self, auth::Tokens, ServeOptions};
use torqued::wire::frames::{push_frame, Kind, MAGIC};
use torqued::wire::proto::v1 as pb;

use super::grpc_batch::short_move;

const TOKEN_A: &str = "token-of-lab-a-0123456789";
const TOKEN_B: &str = "token-of-lab-b-0123456789";

/// A server on a Unix socket in a fresh directory; the socket's path, the gRPC client's URL, and
/// the switch that stops the server (its task's handle tells when it has).
struct Served {
    dir: PathBuf,
    path: PathBuf,
    url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<Result<(), server::ServeError>>,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

async fn serve(name: &str, options: ServeOptions) -> Served {
    let dir = std::env::temp_dir().join(format!("torqued-frames-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("torqued.sock");
    let listen: ListenAddr = format!("unix:{}", path.display()).parse().unwrap();
    let (listener, url) = listen.bind().await.unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(server::serve_on(listener, options, async {
        let _ = stopped.await;
    }));
    Served {
        dir,
        path,
        url,
        stop: Some(stop),
        task,
    }
}

async fn grpc(url: &str, token: Option<&str>) -> Client {
    let mut cfg = ClientConfig::plaintext(url.to_string());
    cfg.token = token.map(str::to_string);
    Client::connect(&cfg).await.unwrap()
}

async fn create(client: &mut Client) -> String {
    client
        .create_session(preset_request("paper-sim"))
        .await
        .unwrap()
        .session
        .unwrap()
        .id
}

/// Runs blocking framed-client work off the test's runtime (which also runs the server's accept
/// loop).
async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    tokio::time::timeout(Duration::from_secs(30), tokio::task::spawn_blocking(f))
        .await
        .expect("within 30 s")
        .unwrap()
}

fn open(path: &Path, token: Option<&str>, id: &str) -> Result<FramedStream, FramedError> {
    FramedStream::open(path, token, id, Some(Duration::from_secs(20)))
}

/// The sample at step k: a motion that exercises every joint.
fn state(k: u64) -> pb::StateSample {
    let t = k as f64 * 1e-3;
    pb::StateSample {
        seq: k,
        t_s: t,
        q_rad: vec![0.3 * t.sin(), -0.2 * t, 0.05, 0.3 * (2.0 * t).sin()],
        qd_rad_s: vec![0.3 * t.cos(), -0.2, 0.0, 0.6 * (2.0 * t).cos()],
        restart: k == 40,
    }
}

/// A minimum-jerk move ending at `end_s`: its trajectory-end event comes mid-run.
fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// Every server message a gRPC Control stream gives for one sample: up to its torque or its
/// refusal, and a trajectory-end event that follows at once.
async fn grpc_answers(stream: &mut ControlStream, s: &pb::StateSample) -> Vec<pb::ControlResponse> {
    // The whole message (its restart flag too).
    stream
        .send(pb::control_request::Msg::State(s.clone()))
        .await
        .unwrap();
    let mut out = Vec::new();
    loop {
        let m = tokio::time::timeout(Duration::from_secs(20), stream.next())
            .await
            .unwrap()
            .unwrap()
            .unwrap();
        let done = !matches!(&m, pb::control_response::Msg::Event(e)
            if e.kind != pb::EventKind::SampleRejected as i32);
        out.push(pb::ControlResponse { msg: Some(m) });
        if done {
            return out;
        }
    }
}

fn framed_answers(stream: &mut FramedStream, s: &pb::StateSample) -> Vec<pb::ControlResponse> {
    let msg = pb::ControlRequest {
        msg: Some(pb::control_request::Msg::State(s.clone())),
    };
    stream.send(&msg).unwrap();
    let mut out = Vec::new();
    loop {
        let m = stream.message().unwrap();
        let done = !matches!(&m, pb::control_response::Msg::Event(e)
            if e.kind != pb::EventKind::SampleRejected as i32);
        out.push(pb::ControlResponse { msg: Some(m) });
        if done {
            return out;
        }
    }
}

/// Two sessions of the same preset, one on a gRPC Control stream and one on a framed stream
/// over the same socket, given the same messages (a trajectory update whose end comes mid-run,
/// a restart, a refused sample, a second attach): the same answers, every torque to the bit,
/// every event alike, the trajectory-end event after its torque on both.
#[tokio::test]
async fn a_framed_stream_answers_as_a_control_stream_does_bit_for_bit() {
    let served = serve("bits", ServeOptions::default()).await;
    let mut client = grpc(&served.url, None).await;
    let (a, b) = (create(&mut client).await, create(&mut client).await);
    let mut control = client.open(&a).await.unwrap();
    let path = served.path.clone();
    let b2 = b.clone();
    let mut framed = blocking(move || open(&path, None, &b2).unwrap()).await;
    assert_eq!(framed.session.id, b);
    assert_eq!(framed.session.state, pb::SessionState::Attached as i32);

    let update = short_move(0.05);
    control.update_trajectory(update.clone()).await.unwrap();
    let msg = pb::ControlRequest {
        msg: Some(pb::control_request::Msg::Trajectory(update)),
    };
    framed = blocking(move || {
        framed.send(&msg).unwrap();
        framed
    })
    .await;
    let mut bad = state(30);
    bad.q_rad[2] = f64::NAN;
    let mut samples: Vec<pb::StateSample> = (0..120).map(state).collect();
    samples.insert(30, bad);
    let (mut torques, mut events) = (0, 0);
    for s in samples {
        let from_grpc = grpc_answers(&mut control, &s).await;
        let s2 = s.clone();
        let (f, from_frames) = blocking(move || {
            let answers = framed_answers(&mut framed, &s2);
            (framed, answers)
        })
        .await;
        framed = f;
        assert_eq!(from_grpc.len(), from_frames.len(), "sample {}", s.seq);
        for (g, f) in from_grpc.iter().zip(&from_frames) {
            match (&g.msg, &f.msg) {
                (
                    Some(pb::control_response::Msg::Torque(g)),
                    Some(pb::control_response::Msg::Torque(f)),
                ) => {
                    torques += 1;
                    assert_eq!(bits(&g.tau_nm), bits(&f.tau_nm), "sample {}", s.seq);
                    assert_eq!(g, f, "sample {}", s.seq);
                }
                (
                    Some(pb::control_response::Msg::Event(g)),
                    Some(pb::control_response::Msg::Event(f)),
                ) => {
                    events += 1;
                    assert_eq!(g, f, "sample {}", s.seq);
                }
                other => panic!("sample {}: different answers {other:?}", s.seq),
            }
        }
    }
    assert_eq!(torques, 120);
    // The refused NaN sample and the trajectory's end.
    assert_eq!(events, 2);
    // A second attach is refused on both, by the same event.
    let again = pb::control_request::Msg::Attach(pb::Attach {
        session_id: a.clone(),
    });
    control.send(again).await.unwrap();
    let from_grpc = tokio::time::timeout(Duration::from_secs(20), control.next())
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    let attach = pb::ControlRequest {
        msg: Some(pb::control_request::Msg::Attach(pb::Attach {
            session_id: b.clone(),
        })),
    };
    let (_framed, reply) = blocking(move || {
        framed.send(&attach).unwrap();
        let r = framed.message().unwrap();
        (framed, r)
    })
    .await;
    let pb::control_response::Msg::Event(e) = reply else {
        panic!("a second attach: {reply:?}");
    };
    assert_eq!(e.field, "attach");
    assert_eq!(pb::control_response::Msg::Event(e), from_grpc);
}

fn open_batch(path: &Path, ids: &[String]) -> Result<FramedBatch, FramedError> {
    FramedBatch::open(path, None, ids, Some(Duration::from_secs(20)))
}

/// A framed batch answers as a ControlBatch stream does, to the bit: three sessions on each,
/// the same messages — a trajectory update, samples in reverse order, a NaN sample, a sample
/// naming no session, a restart, the trajectory's end — reply for reply; a second attach is
/// refused by an event naming `attach`; and a wrong batch open (a repeated, unknown or busy
/// entry, too many, neither or both kinds of open, a wrong frame after it) is refused by code
/// and part, changing nothing (the sessions then attach).
#[tokio::test]
async fn a_framed_batch_answers_as_a_control_batch_stream_does_bit_for_bit() {
    let served = serve("batch", ServeOptions::default()).await;
    let mut client = grpc(&served.url, None).await;
    let (mut on_grpc, mut on_frames) = (Vec::new(), Vec::new());
    for _ in 0..3 {
        on_grpc.push(create(&mut client).await);
        on_frames.push(create(&mut client).await);
    }
    let busy = create(&mut client).await;
    let path = served.path.clone();
    // Refusals first: each names the entry at fault and takes no session (the sessions named
    // before it are given back: the batch below attaches them).
    let (p, ids, b2) = (path.clone(), on_frames.clone(), busy.clone());
    let (holder, refused) = blocking(move || {
        let holder = open(&p, None, &b2).unwrap();
        let refused = match open_batch(&p, &[ids[0].clone(), b2]) {
            Err(FramedError::Ended { code, field, .. }) => (code, field),
            other => panic!("a batch with a busy session: {:?}", other.map(|_| ())),
        };
        (holder, refused)
    })
    .await;
    assert_eq!(
        refused,
        (Code::FailedPrecondition, "open.session_ids[1]".to_string())
    );
    // Both a session and a batch named; then a single-stream frame after a batch open.
    let (p, ids) = (path.clone(), on_frames.clone());
    let (both, wrong_kind) = blocking(move || {
        let both = raw_status(
            &p,
            &frame(
                Kind::Open,
                &pb::FrameOpen {
                    session_id: ids[0].clone(),
                    session_ids: vec![ids[1].clone()],
                    ..Default::default()
                },
            ),
        );
        let mut s = UnixStream::connect(&p).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        let mut bytes = frame(
            Kind::Open,
            &pb::FrameOpen {
                session_ids: vec![ids[1].clone()],
                ..Default::default()
            },
        );
        push_frame(&mut bytes, Kind::Request, &pb::ControlRequest::default());
        s.write_all(&bytes).unwrap();
        let mut reader = torqued::wire::frames::FrameReader::new(s);
        assert_eq!(reader.next(1 << 20).unwrap().0, Kind::BatchResponse);
        let (kind, body) = reader.next(1 << 20).unwrap();
        assert_eq!(kind, Kind::Status);
        (both, pb::FrameStatus::decode(body).unwrap())
    })
    .await;
    assert_eq!(
        (both.code, both.field.as_str()),
        (Code::InvalidArgument as i32, "open.session_id")
    );
    assert_eq!(
        (wrong_kind.code, wrong_kind.field.as_str()),
        (Code::InvalidArgument as i32, "frame.kind")
    );
    drop(holder);
    let ids = vec![
        on_frames[0].clone(),
        on_frames[1].clone(),
        on_frames[0].clone(),
    ];
    let unknown = vec![on_frames[0].clone(), "no-such-session".to_string()];
    let too_many: Vec<String> = (0..65).map(|i| format!("s{i}")).collect();
    let p = path.clone();
    let refusals = blocking(move || {
        [ids, unknown, too_many, Vec::new()].map(|ids| match open_batch(&p, &ids) {
            Err(FramedError::Ended { code, field, .. }) => (code, field),
            Err(e) => panic!("not a status: {e}"),
            Ok(_) => panic!("a wrong batch opened"),
        })
    })
    .await;
    assert_eq!(
        refusals,
        [
            (Code::InvalidArgument, "open.session_ids[2]".to_string()),
            (Code::NotFound, "open.session_ids[1]".to_string()),
            (Code::InvalidArgument, "open.session_ids".to_string()),
            // Neither a session nor a batch.
            (Code::InvalidArgument, "open.session_id".to_string()),
        ]
    );

    let mut batch = client.open_batch(&on_grpc).await.unwrap();
    let (p, ids) = (path.clone(), on_frames.clone());
    let mut framed = blocking(move || open_batch(&p, &ids).unwrap()).await;
    let attached: Vec<_> = framed.sessions.iter().map(|s| s.id.clone()).collect();
    assert_eq!(attached, on_frames, "in the open's order");
    assert!(framed
        .sessions
        .iter()
        .all(|s| s.state == pb::SessionState::Attached as i32));

    batch.update_trajectory(1, short_move(0.05)).await.unwrap();
    let update = pb::BatchRequest {
        msg: Some(pb::batch_request::Msg::Trajectory(
            pb::BatchTrajectoryUpdate {
                session: 1,
                update: Some(short_move(0.05)),
            },
        )),
    };
    framed = blocking(move || {
        framed.send(&update).unwrap();
        framed
    })
    .await;
    let (mut torques, mut events) = (0, 0);
    for k in 0..120u64 {
        let mut samples: Vec<pb::BatchSample> = (0..3u32)
            .rev()
            .map(|session| pb::BatchSample {
                session,
                state: Some(state(k)),
            })
            .collect();
        if k == 30 {
            samples[0].state.as_mut().unwrap().q_rad[1] = f64::NAN;
        }
        if k == 50 {
            samples.push(pb::BatchSample {
                session: 7,
                state: Some(state(k)),
            });
        }
        let from_grpc = tokio::time::timeout(Duration::from_secs(20), batch.step(samples.clone()))
            .await
            .unwrap()
            .unwrap();
        let msg = pb::BatchRequest {
            msg: Some(pb::batch_request::Msg::Samples(pb::SampleBatch { samples })),
        };
        let (f, from_frames) = blocking(move || {
            let r = framed.step(&msg).unwrap();
            (framed, r.replies)
        })
        .await;
        framed = f;
        assert_eq!(from_grpc.len(), from_frames.len(), "step {k}");
        for (g, f) in from_grpc.iter().zip(&from_frames) {
            match (&g.reply, &f.reply) {
                (
                    Some(pb::batch_reply::Reply::Torque(gt)),
                    Some(pb::batch_reply::Reply::Torque(ft)),
                ) => {
                    torques += 1;
                    assert_eq!(bits(&gt.tau_nm), bits(&ft.tau_nm), "step {k}");
                }
                (
                    Some(pb::batch_reply::Reply::Event(_)),
                    Some(pb::batch_reply::Reply::Event(_)),
                ) => events += 1,
                other => panic!("step {k}: different answers {other:?}"),
            }
            assert_eq!(g, f, "step {k}");
        }
    }
    // Three a step, but the NaN sample; the NaN, the unknown session, the trajectory's end.
    assert_eq!((torques, events), (359, 3));
    let again = pb::BatchRequest {
        msg: Some(pb::batch_request::Msg::Attach(pb::BatchAttach {
            session_ids: on_frames.clone(),
        })),
    };
    let reply = blocking(move || framed.step(&again).unwrap()).await;
    let [pb::BatchReply {
        reply: Some(pb::batch_reply::Reply::Event(e)),
        ..
    }] = &reply.replies[..]
    else {
        panic!("a second attach: {reply:?}");
    };
    assert_eq!(e.field, "attach");
}

/// Writes raw bytes to the socket and reads the FrameStatus the server answers with.
fn raw_status(path: &Path, bytes: &[u8]) -> pb::FrameStatus {
    let mut s = UnixStream::connect(path).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    s.write_all(bytes).unwrap();
    let mut reader = torqued::wire::frames::FrameReader::new(s);
    let (kind, body) = reader.next(1 << 20).unwrap();
    assert_eq!(kind, Kind::Status);
    let status = pb::FrameStatus::decode(body).unwrap();
    // Then the server closes.
    assert!(reader.next(1 << 20).is_err());
    status
}

fn frame(kind: Kind, msg: &impl Message) -> Vec<u8> {
    let mut v = MAGIC.to_vec();
    push_frame(&mut v, kind, msg);
    v
}

fn open_frame(token: &str, id: &str) -> Vec<u8> {
    frame(
        Kind::Open,
        &pb::FrameOpen {
            token: token.into(),
            session_id: id.into(),
            ..Default::default()
        },
    )
}

fn ended(r: Result<FramedStream, FramedError>) -> (Code, String, String) {
    match r {
        Err(FramedError::Ended {
            code,
            message,
            field,
        }) => (code, message, field),
        Err(e) => panic!("not a status: {e}"),
        Ok(_) => panic!("opened"),
    }
}

/// Each wrong open or frame is refused with its code and the part at fault, and changes
/// nothing: afterwards the session attaches (framed or over gRPC) and steps as before; tokens
/// and ownership hold as on gRPC.
#[tokio::test]
async fn a_wrong_framed_stream_is_refused_by_code_and_part_and_changes_nothing() {
    let tokens = Tokens::new(vec![
        ("lab-a".into(), TOKEN_A.into()),
        ("lab-b".into(), TOKEN_B.into()),
    ])
    .unwrap();
    let served = serve(
        "refusals",
        ServeOptions {
            tokens: Some(tokens),
            ..Default::default()
        },
    )
    .await;
    let mut client = grpc(&served.url, Some(TOKEN_A)).await;
    let id = create(&mut client).await;
    let path = served.path.clone();
    let id2 = id.clone();
    blocking(move || {
        let (id, path) = (id2, path.as_path());
        // Tokens and ownership.
        let (code, _, field) = ended(open(path, None, &id));
        assert_eq!(
            (code, field.as_str()),
            (Code::Unauthenticated, "open.token")
        );
        let (code, _, field) = ended(open(path, Some("token-of-nobody-0123456789"), &id));
        assert_eq!(
            (code, field.as_str()),
            (Code::Unauthenticated, "open.token")
        );
        let (code, _, field) = ended(open(path, Some(TOKEN_B), &id));
        assert_eq!(
            (code, field.as_str()),
            (Code::PermissionDenied, "open.session_id")
        );
        let (code, _, field) = ended(open(path, Some(TOKEN_A), "no-such-session"));
        assert_eq!((code, field.as_str()), (Code::NotFound, "open.session_id"));
        // Malformed streams, each by its part.
        let mut bad_magic = b"TQFRAMEX".to_vec();
        bad_magic.extend_from_slice(&open_frame(TOKEN_A, &id)[8..]);
        let s = raw_status(path, &bad_magic);
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::InvalidArgument as i32, "magic")
        );
        let s = raw_status(path, &frame(Kind::Request, &pb::ControlRequest::default()));
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::InvalidArgument as i32, "frame.kind")
        );
        let mut unknown = MAGIC.to_vec();
        unknown.extend_from_slice(&[0, 0, 0, 0, 77]);
        let s = raw_status(path, &unknown);
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::InvalidArgument as i32, "frame.kind")
        );
        assert!(s.message.contains("77"), "{}", s.message);
        let mut huge = MAGIC.to_vec();
        huge.extend_from_slice(&[0, 0, 0, 0x7f, Kind::Open as u8]);
        let s = raw_status(path, &huge);
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::ResourceExhausted as i32, "frame.length")
        );
        let mut garbage = MAGIC.to_vec();
        garbage.extend_from_slice(&[3, 0, 0, 0, Kind::Open as u8, 0xff, 0xff, 0xff]);
        let s = raw_status(path, &garbage);
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::InvalidArgument as i32, "frame.body")
        );
        // Attached, then a bad frame: refused by its part, the session kept for a re-attach.
        let mut bytes = open_frame(TOKEN_A, &id);
        push_frame(&mut bytes, Kind::Open, &pb::FrameOpen::default());
        let mut sock = UnixStream::connect(path).unwrap();
        sock.set_read_timeout(Some(Duration::from_secs(20)))
            .unwrap();
        sock.write_all(&bytes).unwrap();
        let mut reader = torqued::wire::frames::FrameReader::new(sock);
        let (kind, _) = reader.next(1 << 20).unwrap();
        assert_eq!(kind, Kind::Response, "the Attached");
        let (kind, body) = reader.next(1 << 20).unwrap();
        assert_eq!(kind, Kind::Status);
        let s = pb::FrameStatus::decode(body).unwrap();
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::InvalidArgument as i32, "frame.kind")
        );
        drop(reader);
        // A framed stream holds the session: a second one is refused until it lets go.
        let mut first = open(path, Some(TOKEN_A), &id).unwrap();
        let (code, _, _) = ended(open(path, Some(TOKEN_A), &id));
        assert_eq!(code, Code::FailedPrecondition);
        let Reply::Torque(t) = first
            .step(0, 0.0, &[0.1, 0.0, 0.0, 0.0], &[0.0; 4])
            .unwrap()
        else {
            panic!("no torque");
        };
        assert_eq!(t.tau_nm.len(), 4);
    })
    .await;
    // Nothing was taken: the session is still the caller's, and attaches over gRPC once the
    // framed stream is gone (the server notices the close at once).
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    let mut stream = loop {
        match client.open(&id).await {
            Ok(s) => break s,
            Err(e) if std::time::Instant::now() < deadline => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(e) => panic!("the session never came back: {e}"),
        }
    };
    assert!(matches!(
        stream
            .step(1, 0.001, &[0.1, 0.0, 0.0, 0.0], &[0.0; 4])
            .await
            .unwrap(),
        Reply::Torque(_)
    ));
}

/// CloseSession ends the session's framed stream (or the framed batch that carries it) with
/// NOT_FOUND at its next sample; a stopping server ends an idle stream and an idle batch with
/// UNAVAILABLE, and stops without waiting out its grace for them.
#[tokio::test]
async fn a_closed_session_and_a_stopping_server_end_a_framed_stream_and_batch() {
    let mut served = serve(
        "ends",
        ServeOptions {
            shutdown_grace: Duration::from_secs(30),
            ..Default::default()
        },
    )
    .await;
    let mut client = grpc(&served.url, None).await;
    let (a, b) = (create(&mut client).await, create(&mut client).await);
    // And two batches: one of whose sessions will be closed, one that idles.
    let (c, d, e) = (
        create(&mut client).await,
        create(&mut client).await,
        create(&mut client).await,
    );
    let path = served.path.clone();
    let tick = |k: u64, sessions: u32| pb::BatchRequest {
        msg: Some(pb::batch_request::Msg::Samples(pb::SampleBatch {
            samples: (0..sessions)
                .map(|session| pb::BatchSample {
                    session,
                    state: Some(state(k)),
                })
                .collect(),
        })),
    };
    let (cd, c2, d2, path2) = (vec![c.clone(), d.clone()], c.clone(), d, path.clone());
    let (mut fa, fb, mut fcd, fe) = blocking(move || {
        let mut fa = open(&path, None, &a).unwrap();
        let mut fb = open(&path, None, &b).unwrap();
        fa.step(0, 0.0, &[0.0; 4], &[0.0; 4]).unwrap();
        fb.step(0, 0.0, &[0.0; 4], &[0.0; 4]).unwrap();
        let mut fcd = open_batch(&path, &cd).unwrap();
        let mut fe = open_batch(&path, &[e]).unwrap();
        assert_eq!(fcd.step(&tick(0, 2)).unwrap().replies.len(), 2);
        assert_eq!(fe.step(&tick(0, 1)).unwrap().replies.len(), 1);
        (fa, fb, fcd, fe)
    })
    .await;
    client.close_session(&fa.session.id).await.unwrap();
    client.close_session(&c2).await.unwrap();
    fa = blocking(move || {
        match fa.step(1, 0.001, &[0.0; 4], &[0.0; 4]) {
            Err(FramedError::Ended { code, .. }) => assert_eq!(code, Code::NotFound),
            other => panic!("after CloseSession: {:?}", other.map(|_| ())),
        }
        match fcd.step(&tick(1, 2)) {
            Err(FramedError::Ended { code, message, .. }) => {
                assert_eq!(code, Code::NotFound);
                assert!(message.contains(&c), "{message}");
            }
            other => panic!("a batch after CloseSession: {:?}", other.map(|_| ())),
        }
        // The batch's other session was given back: it attaches again.
        let mut again = open(&path2, None, &d2).unwrap();
        again.step(0, 0.0, &[0.0; 4], &[0.0; 4]).unwrap();
        fa
    })
    .await;
    drop(fa);
    // The idle framed stream sees the stop within its poll, and the server returns well
    // inside its 30 s grace.
    let started = std::time::Instant::now();
    let _ = served.stop.take().unwrap().send(());
    let mut fb = fb;
    let status = blocking(move || loop {
        match fb.message() {
            Err(FramedError::Ended { code, .. }) => break code,
            Err(e) => panic!("ended without a status: {e}"),
            Ok(_) => continue,
        }
    })
    .await;
    assert_eq!(status, Code::Unavailable);
    let mut fe = fe;
    let status = blocking(move || loop {
        match fe.message() {
            Err(FramedError::Ended { code, .. }) => break code,
            Err(e) => panic!("a batch ended without a status: {e}"),
            Ok(_) => continue,
        }
    })
    .await;
    assert_eq!(status, Code::Unavailable);
    tokio::time::timeout(Duration::from_secs(20), &mut served.task)
        .await
        .expect("the server stopped")
        .unwrap()
        .unwrap();
    assert!(started.elapsed() < Duration::from_secs(20));
}

/// A framed client that does not open within the attach timeout is told so, naming what it
/// had not sent; framed connections are bounded by the session limit; one still opening when
/// the server stops is told UNAVAILABLE at once (not at its 60 s timeout).
#[tokio::test]
async fn a_framed_open_is_bounded_by_the_attach_timeout_and_by_the_stop() {
    let limits = server::Limits {
        attach_timeout: Duration::from_millis(300),
        ..Default::default()
    };
    let served = serve(
        "timeout",
        ServeOptions {
            limits,
            ..Default::default()
        },
    )
    .await;
    let path = served.path.clone();
    blocking(move || {
        let s = raw_status(&path, &MAGIC[..3]);
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::DeadlineExceeded as i32, "magic")
        );
        let s = raw_status(&path, &MAGIC);
        assert_eq!(
            (s.code, s.field.as_str()),
            (Code::DeadlineExceeded as i32, "open")
        );
        assert!(s.message.contains("0.3 s"), "{}", s.message);
    })
    .await;

    let mut slow = serve(
        "stop-in-open",
        ServeOptions {
            limits: server::Limits {
                attach_timeout: Duration::from_secs(60),
                max_sessions: 1,
                max_sessions_per_principal: 1,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .await;
    let path = slow.path.clone();
    let opening = tokio::task::spawn_blocking(move || raw_status(&path, &MAGIC));
    // The magic is in (sniffed, on its thread) before the next connection and the stop.
    tokio::time::sleep(Duration::from_millis(300)).await;
    let path = slow.path.clone();
    let s = blocking(move || raw_status(&path, &open_frame("", "any"))).await;
    assert_eq!(s.code, Code::ResourceExhausted as i32, "{s:?}");
    assert!(s.message.contains("max_sessions"), "{}", s.message);
    let _ = slow.stop.take().unwrap().send(());
    let s = tokio::time::timeout(Duration::from_secs(30), opening)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(s.code, Code::Unavailable as i32, "{s:?}");
    tokio::time::timeout(Duration::from_secs(30), &mut slow.task)
        .await
        .expect("the server stopped")
        .unwrap()
        .unwrap();
}
