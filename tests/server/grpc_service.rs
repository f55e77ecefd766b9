//! The gRPC service in-process: a real tonic server on an ephemeral 127.0.0.1 port, driven by the
//! generated Rust client. Every torque is compared bit for bit with a local `Session` fed the same
//! samples.

use std::time::Duration;

use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;
use torqued::control::{ControllerConfig, ControllerGains, ControllerKind};
use torqued::model::ArmModel;
use torqued::server;
use torqued::session::{Command, Session, SessionConfig, Start, StateSample, VelocitySource};
use torqued::trajectory::Case;
use torqued::wire::proto::v1 as pb;
use torqued::wire::proto::v1::control_service_client::ControlServiceClient;

type Client = ControlServiceClient<tonic::transport::Channel>;

async fn start() -> (Client, tokio::sync::oneshot::Sender<()>) {
    let (client, stop, _, _) = start_full().await;
    (client, stop)
}

/// The client, the stop switch, the server task and the address.
async fn start_full() -> (
    Client,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), server::ServeError>>,
    std::net::SocketAddr,
) {
    let (addr, stop, server) = serve(server::ServeOptions {
        limits: server::Limits {
            max_sessions: 4,
            ..Default::default()
        },
        ..Default::default()
    })
    .await;
    let client = ControlServiceClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    (client, stop, server, addr)
}

/// A server with `options` on an ephemeral 127.0.0.1 port: its address, its stop switch and its
/// task.
async fn serve(
    options: server::ServeOptions,
) -> (
    std::net::SocketAddr,
    tokio::sync::oneshot::Sender<()>,
    tokio::task::JoinHandle<Result<(), server::ServeError>>,
) {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(server::serve_on(listener, options, async {
        let _ = stopped.await;
    }));
    (addr, stop, server)
}

/// A new paper-sim session's id.
async fn new_session(client: &mut Client) -> String {
    client
        .create_session(create_request())
        .await
        .unwrap()
        .into_inner()
        .session
        .unwrap()
        .id
}

/// The server task ends, without an error, within 20 s.
async fn expect_stopped(server: tokio::task::JoinHandle<Result<(), server::ServeError>>) {
    tokio::time::timeout(Duration::from_secs(20), server)
        .await
        .expect("server stopped")
        .unwrap()
        .unwrap();
}

async fn channel(addr: std::net::SocketAddr) -> tonic::transport::Channel {
    tonic::transport::Channel::from_shared(format!("http://{addr}"))
        .unwrap()
        .connect()
        .await
        .unwrap()
}

/// DFONTSM-STA with the paper-sim gains on paper-arm, client velocities, 1 ms, the benchmark
/// sinusoid.
fn create_request() -> pb::CreateSessionRequest {
    torqued::client::preset_request("paper-sim")
}

/// The same session, locally.
fn local_session() -> Session {
    let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
    let mut cfg = SessionConfig::new(
        ArmModel::paper_arm(),
        ControllerConfig::new(gains, 1e-3),
        VelocitySource::Client,
    );
    cfg.trajectory = Some(Case::preset("paper-benchmark").unwrap().trajectory);
    Session::new(cfg).unwrap().0
}

fn state(seq: u64, t: f64) -> (Vec<f64>, Vec<f64>) {
    let _ = seq;
    (
        vec![0.4 * t.sin(), -0.1 * t, 0.05, 0.3 * (2.0 * t).sin()],
        vec![0.4 * t.cos(), -0.1, 0.0, 0.6 * (2.0 * t).cos()],
    )
}

fn state_msg(seq: u64, t: f64) -> pb::ControlRequest {
    let (q, qd) = state(seq, t);
    pb::ControlRequest {
        msg: Some(pb::control_request::Msg::State(pb::StateSample {
            seq,
            t_s: t,
            q_rad: q,
            qd_rad_s: qd,
            restart: false,
        })),
    }
}

fn attach_msg(id: &str) -> pb::ControlRequest {
    pb::ControlRequest {
        msg: Some(pb::control_request::Msg::Attach(pb::Attach {
            session_id: id.into(),
        })),
    }
}

async fn open(
    client: &mut Client,
    id: &str,
) -> (
    mpsc::Sender<pb::ControlRequest>,
    tonic::Streaming<pb::ControlResponse>,
) {
    let (tx, rx) = mpsc::channel(16);
    tx.send(attach_msg(id)).await.unwrap();
    let mut inbound = client
        .control(ReceiverStream::new(rx))
        .await
        .unwrap()
        .into_inner();
    match inbound.message().await.unwrap().unwrap().msg {
        Some(pb::control_response::Msg::Attached(a)) => assert_eq!(a.session.unwrap().id, id),
        other => panic!("expected Attached, got {other:?}"),
    }
    (tx, inbound)
}

async fn next(inbound: &mut tonic::Streaming<pb::ControlResponse>) -> pb::control_response::Msg {
    tokio::time::timeout(Duration::from_secs(20), inbound.message())
        .await
        .expect("a reply within 20 s")
        .unwrap()
        .unwrap()
        .msg
        .unwrap()
}

fn expect_torque(msg: pb::control_response::Msg) -> pb::TorqueCommand {
    match msg {
        pb::control_response::Msg::Torque(t) => t,
        other => panic!("expected a torque, got {other:?}"),
    }
}

fn local_step(local: &mut Session, seq: u64, t: f64) -> Command {
    let (q, qd) = state(seq, t);
    let mut cmd = Command::default();
    local
        .step(
            &StateSample {
                seq,
                t_s: t,
                q_rad: &q,
                qd_rad_s: &qd,
                restart: false,
            },
            &mut cmd,
        )
        .unwrap();
    cmd
}

#[tokio::test]
async fn torques_over_grpc_are_bit_identical_to_a_local_session_across_a_reattach() {
    let (mut client, _stop) = start().await;
    let created = client
        .create_session(create_request())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        created.warnings.len(),
        4,
        "the paper-sim gains break Section 4's condition"
    );
    let id = created.session.unwrap().id;
    assert_eq!(id.len(), 32);
    let mut local = local_session();
    let (tx, mut inbound) = open(&mut client, &id).await;
    for k in 0..300u64 {
        let t = k as f64 * 1e-3;
        tx.send(state_msg(k, t)).await.unwrap();
        let got = expect_torque(next(&mut inbound).await);
        let want = local_step(&mut local, k, t);
        assert_eq!(got.seq, k);
        assert!((got.deadline_s - (t + 1e-3)).abs() < 1e-15);
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&got.tau_nm),
            bits(&want.control.tau_nm[..4]),
            "sample {k}"
        );
    }
    // End the stream; the session survives and a new stream resumes it exactly.
    drop(tx);
    assert!(
        tokio::time::timeout(Duration::from_secs(20), inbound.message())
            .await
            .unwrap()
            .unwrap()
            .is_none()
    );
    let mut attached = None;
    for _ in 0..100 {
        let s = client
            .get_session(pb::GetSessionRequest {
                session_id: id.clone(),
            })
            .await
            .unwrap()
            .into_inner();
        if s.state == pb::SessionState::Idle as i32 {
            attached = Some(s);
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(
        attached.expect("the stream released the session").samples,
        300
    );
    let (tx, mut inbound) = open(&mut client, &id).await;
    for k in 300..400u64 {
        let t = k as f64 * 1e-3;
        tx.send(state_msg(k, t)).await.unwrap();
        let got = expect_torque(next(&mut inbound).await);
        let want = local_step(&mut local, k, t);
        assert_eq!(
            got.tau_nm,
            want.control.tau_nm[..4].to_vec(),
            "sample {k} after re-attach"
        );
    }
}

#[tokio::test]
async fn a_from_state_session_and_its_restarts_match_a_local_session_bit_for_bit() {
    let (mut client, _stop) = start().await;
    let mut req = create_request();
    req.start = pb::SessionStart::FromState as i32;
    req.start_blend_s = 0.25;
    let id = client
        .create_session(req)
        .await
        .unwrap()
        .into_inner()
        .session
        .unwrap()
        .id;
    let mut local = {
        let gains = ControllerGains::preset(ControllerKind::DfontsmSta, "paper-sim").unwrap();
        let mut cfg = SessionConfig::new(
            ArmModel::paper_arm(),
            ControllerConfig::new(gains, 1e-3),
            VelocitySource::Client,
        );
        cfg.trajectory = Some(Case::preset("paper-benchmark").unwrap().trajectory);
        cfg.start = Some(Start::FromState);
        cfg.start_blend_s = 0.25;
        Session::new(cfg).unwrap().0
    };
    let (tx, mut inbound) = open(&mut client, &id).await;
    for k in 0..300u64 {
        let t = k as f64 * 1e-3;
        let restart = k == 120;
        let mut msg = state_msg(k, t);
        if let Some(pb::control_request::Msg::State(s)) = msg.msg.as_mut() {
            s.restart = restart;
        }
        tx.send(msg).await.unwrap();
        let got = expect_torque(next(&mut inbound).await);
        let (q, qd) = state(k, t);
        let mut want = Command::default();
        local
            .step(
                &StateSample {
                    seq: k,
                    t_s: t,
                    q_rad: &q,
                    qd_rad_s: &qd,
                    restart,
                },
                &mut want,
            )
            .unwrap();
        assert_eq!(got.tau_nm, want.control.tau_nm[..4].to_vec(), "sample {k}");
        if k == 0 || restart {
            // Started from the sample's state: no error to correct.
            let e = &got.diagnostics.as_ref().unwrap().e_rad;
            assert!(e.iter().all(|e| e.abs() < 1e-15), "sample {k}: {e:?}");
        }
    }
}

#[tokio::test]
async fn bad_samples_are_rejected_by_field_and_change_nothing() {
    let (mut client, _stop) = start().await;
    let id = new_session(&mut client).await;
    let mut local = local_session();
    let (tx, mut inbound) = open(&mut client, &id).await;
    tx.send(state_msg(0, 0.0)).await.unwrap();
    expect_torque(next(&mut inbound).await);
    local_step(&mut local, 0, 0.0);
    let bad = [
        (
            pb::StateSample {
                seq: 1,
                t_s: 0.001,
                q_rad: vec![0.0; 3],
                qd_rad_s: vec![0.0; 4],
                restart: false,
            },
            "state.q_rad",
        ),
        (
            pb::StateSample {
                seq: 2,
                t_s: 0.001,
                q_rad: vec![0.0, f64::NAN, 0.0, 0.0],
                qd_rad_s: vec![0.0; 4],
                restart: false,
            },
            "state.q_rad[1]",
        ),
        (
            pb::StateSample {
                seq: 3,
                t_s: 0.0,
                q_rad: vec![0.0; 4],
                qd_rad_s: vec![0.0; 4],
                restart: false,
            },
            "state.t_s",
        ),
        (
            pb::StateSample {
                seq: 4,
                t_s: 0.001,
                q_rad: vec![0.0; 4],
                qd_rad_s: vec![],
                restart: false,
            },
            "state.qd_rad_s",
        ),
    ];
    for (sample, field) in bad {
        let seq = sample.seq;
        tx.send(pb::ControlRequest {
            msg: Some(pb::control_request::Msg::State(sample)),
        })
        .await
        .unwrap();
        match next(&mut inbound).await {
            pb::control_response::Msg::Event(e) => {
                assert_eq!(e.kind, pb::EventKind::SampleRejected as i32);
                assert_eq!(e.field, field);
                assert_eq!(e.seq, seq);
            }
            other => panic!("expected a rejection, got {other:?}"),
        }
    }
    // The session is as if the bad samples never came.
    tx.send(state_msg(5, 0.001)).await.unwrap();
    let got = expect_torque(next(&mut inbound).await);
    assert_eq!(
        got.tau_nm,
        local_step(&mut local, 5, 0.001).control.tau_nm[..4].to_vec()
    );
}

#[tokio::test]
async fn attach_errors_have_the_right_codes() {
    let (mut client, _stop) = start().await;
    let (tx, rx) = mpsc::channel(4);
    tx.send(attach_msg("0123456789abcdef0123456789abcdef"))
        .await
        .unwrap();
    let err = client.control(ReceiverStream::new(rx)).await.unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    let (tx, rx) = mpsc::channel(4);
    tx.send(state_msg(0, 0.0)).await.unwrap();
    let err = client.control(ReceiverStream::new(rx)).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    let id = new_session(&mut client).await;
    let (_keep, _inbound) = open(&mut client, &id).await;
    let (tx, rx) = mpsc::channel(4);
    tx.send(attach_msg(&id)).await.unwrap();
    let err = client.control(ReceiverStream::new(rx)).await.unwrap_err();
    assert_eq!(err.code(), Code::FailedPrecondition, "{err}");
}

#[tokio::test]
async fn create_session_validates_with_field_paths_and_limits_the_count() {
    let (mut client, _stop) = start().await;
    let mut req = create_request();
    req.model = Some(pb::ArmModelSpec {
        source: Some(pb::arm_model_spec::Source::Preset("nope".into())),
    });
    let err = client.create_session(req).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(
        err.message().starts_with("model.preset:"),
        "{}",
        err.message()
    );
    let mut req = create_request();
    req.controller.as_mut().unwrap().kind = 0;
    assert!(client
        .create_session(req)
        .await
        .unwrap_err()
        .message()
        .starts_with("controller.kind:"));
    let mut req = create_request();
    req.torque_limits_nm = vec![1.0, 2.0];
    assert!(client
        .create_session(req)
        .await
        .unwrap_err()
        .message()
        .starts_with("torque_limits_nm:"));
    let mut req = create_request();
    if let Some(pb::trajectory::Kind::Sinusoid(s)) =
        req.initial_trajectory.as_mut().unwrap().kind.as_mut()
    {
        s.joints[2].frequency_hz = f64::INFINITY;
    }
    let err = client.create_session(req).await.unwrap_err();
    assert!(
        err.message()
            .starts_with("initial_trajectory.sinusoid.joint[2].frequency_hz:"),
        "{}",
        err.message()
    );
    let mut req = create_request();
    req.start = 7;
    let err = client.create_session(req).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().starts_with("start: "), "{}", err.message());
    let mut req = create_request();
    req.start_blend_s = -0.5;
    let err = client.create_session(req).await.unwrap_err();
    assert!(
        err.message().starts_with("start_blend_s: ") && err.message().ends_with("got -0.5"),
        "{}",
        err.message()
    );
    // The server was started with room for 4 sessions.
    for _ in 0..4 {
        client.create_session(create_request()).await.unwrap();
    }
    assert_eq!(
        client
            .create_session(create_request())
            .await
            .unwrap_err()
            .code(),
        Code::ResourceExhausted
    );
    let listed = client
        .list_sessions(pb::ListSessionsRequest {})
        .await
        .unwrap()
        .into_inner()
        .sessions;
    assert_eq!(listed.len(), 4);
    client
        .close_session(pb::CloseSessionRequest {
            session_id: listed[0].id.clone(),
        })
        .await
        .unwrap();
    let err = client
        .get_session(pb::GetSessionRequest {
            session_id: listed[0].id.clone(),
        })
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::NotFound);
    client.create_session(create_request()).await.unwrap();
}

#[tokio::test]
async fn echo_returns_its_payload() {
    let (mut client, _stop) = start().await;
    let r = client
        .echo(pb::EchoRequest {
            payload: vec![1, 2, 3],
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.payload, vec![1, 2, 3]);
}

#[tokio::test]
async fn health_and_reflection_describe_the_server() {
    use tonic_health::pb::health_client::HealthClient;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::{
        server_reflection_request, server_reflection_response, ServerReflectionRequest,
    };
    let (_client, _stop, _server, addr) = start_full().await;
    let mut health = HealthClient::new(channel(addr).await);
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: "torqued.v1.ControlService".into(),
        })
        .await
        .unwrap()
        .into_inner()
        .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    let mut reflection = ServerReflectionClient::new(channel(addr).await);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(server_reflection_request::MessageRequest::ListServices(
            String::new(),
        )),
    };
    let mut replies = reflection
        .server_reflection_info(tokio_stream::iter([request]))
        .await
        .unwrap()
        .into_inner();
    let reply = replies.message().await.unwrap().unwrap();
    let Some(server_reflection_response::MessageResponse::ListServicesResponse(list)) =
        reply.message_response
    else {
        panic!("expected a service list, got {reply:?}");
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    for want in ["torqued.v1.ControlService", "grpc.health.v1.Health"] {
        assert!(
            names.iter().any(|n| n == want),
            "{want} missing from {names:?}"
        );
    }
}

#[tokio::test]
async fn shutdown_ends_attached_streams_and_stops_the_server() {
    let (mut client, stop, server, _) = start_full().await;
    let id = new_session(&mut client).await;
    let (_tx, mut inbound) = open(&mut client, &id).await;
    stop.send(()).unwrap();
    // The attached stream is told, and the server finishes despite the idle client.
    let end = tokio::time::timeout(Duration::from_secs(20), inbound.message())
        .await
        .expect("stream ended");
    assert_eq!(end.unwrap_err().code(), Code::Unavailable);
    expect_stopped(server).await;
}

/// Connections are dealt round robin to the server's connection threads, each serving its own
/// copy of the services: five connections on three threads are each served (the same torques
/// as a local session, bit for bit), and a shutdown ends the streams on every thread, stops
/// the server and closes its listener.
#[tokio::test]
async fn connections_on_several_threads_are_served_alike_and_all_stop_with_the_server() {
    let (addr, stop, server) = serve(server::ServeOptions {
        connection_threads: 3,
        ..Default::default()
    })
    .await;
    let mut streams = Vec::new();
    for _ in 0..5 {
        // A channel each: its own connection, so the five land on all three threads.
        let mut client = ControlServiceClient::new(channel(addr).await);
        let id = new_session(&mut client).await;
        streams.push((open(&mut client, &id).await, local_session()));
    }
    for ((tx, inbound), local) in &mut streams {
        for k in 0..3u64 {
            let t = k as f64 * 1e-3;
            tx.send(state_msg(k, t)).await.unwrap();
            let torque = expect_torque(next(inbound).await);
            let want = local_step(local, k, t);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&torque.tau_nm), bits(&want.control.tau_nm[..4]));
        }
    }
    stop.send(()).unwrap();
    for ((_tx, inbound), _) in &mut streams {
        let end = tokio::time::timeout(Duration::from_secs(20), inbound.message())
            .await
            .expect("stream ended");
        assert_eq!(end.unwrap_err().code(), Code::Unavailable);
    }
    expect_stopped(server).await;
    assert!(
        tokio::net::TcpStream::connect(addr).await.is_err(),
        "the listener is closed once the server has stopped"
    );
}

/// A client that stops reading its torques keeps its stream from ending (the server cannot
/// write the rest: HTTP/2 flow control), so a graceful stop would wait for ever: the server
/// gives up after `shutdown_grace`, drops what its connection threads still hold (the
/// connection is closed) and returns.
#[tokio::test]
async fn a_stream_nobody_reads_holds_the_shutdown_no_longer_than_its_grace() {
    let grace = Duration::from_millis(500);
    let (addr, stop, server) = serve(server::ServeOptions {
        shutdown_grace: grace,
        connection_threads: 2,
        ..Default::default()
    })
    .await;
    // Small windows: the server is stuck after ~64 KiB of replies.
    let channel = tonic::transport::Endpoint::from_shared(format!("http://{addr}"))
        .unwrap()
        .initial_stream_window_size(65_535)
        .initial_connection_window_size(65_535)
        .connect()
        .await
        .unwrap();
    let mut client = ControlServiceClient::new(channel);
    let id = new_session(&mut client).await;
    let (tx, mut inbound) = open(&mut client, &id).await;
    let sender = tokio::spawn(async move {
        for k in 0..100_000u64 {
            if tx.send(state_msg(k, k as f64 * 1e-3)).await.is_err() {
                break;
            }
        }
    });
    // Until the server has stopped reading (its replies have nowhere to go).
    tokio::time::sleep(Duration::from_secs(1)).await;
    assert!(
        !sender.is_finished(),
        "the server should be stuck well before 100,000 samples"
    );
    let t0 = std::time::Instant::now();
    stop.send(()).unwrap();
    // The server gives up on the stream and stops.
    expect_stopped(server).await;
    assert!(
        t0.elapsed() >= grace,
        "it stopped before its grace period, so the stream was not holding it: {:?}",
        t0.elapsed()
    );
    // The connection was dropped: the replies already buffered, then a broken connection, not
    // the graceful UNAVAILABLE a stream gets when the server can still finish it (as it could if
    // the connection were left open and the client now read on).
    let end = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            match inbound.message().await {
                Ok(Some(_)) => continue,
                Ok(None) => panic!("the stream ended cleanly: the connection was left open"),
                Err(e) => break e,
            }
        }
    })
    .await
    .expect("the stream ended once the server was gone");
    assert_ne!(end.code(), Code::Unavailable, "{end:?}");
    assert!(end.message().contains("connection"), "{end:?}");
    sender.abort();
}

#[tokio::test]
async fn a_session_left_without_a_stream_expires_after_the_grace_period() {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let options = server::ServeOptions {
        limits: server::Limits {
            max_sessions: 4,
            max_sessions_per_principal: 4,
            detach_grace: Duration::from_millis(200),
            ..Default::default()
        },
        ..Default::default()
    };
    tokio::spawn(server::serve_on(listener, options, std::future::pending()));
    let mut client = ControlServiceClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let id = new_session(&mut client).await;
    // An attached session is kept however long it is attached...
    let (tx, mut inbound) = open(&mut client, &id).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    tx.send(state_msg(0, 0.0)).await.unwrap();
    expect_torque(next(&mut inbound).await);
    // ...and freed once it has had no stream for longer than the grace period.
    drop(tx);
    let mut gone = false;
    for _ in 0..200 {
        match client
            .get_session(pb::GetSessionRequest {
                session_id: id.clone(),
            })
            .await
        {
            Err(e) if e.code() == Code::NotFound => {
                gone = true;
                break;
            }
            _ => tokio::time::sleep(Duration::from_millis(50)).await,
        }
    }
    assert!(
        gone,
        "the session was still there 10 s after its stream ended"
    );
}
