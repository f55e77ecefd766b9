//! The ControlBatch stream: several sessions on one stream. Each session's torques are compared
//! bit for bit with a twin session driven with the same messages on a Control stream of its own
//! (itself checked against a local `Session` in `grpc_service`).

use std::time::Duration;

use tonic::Code;
use torqued::client::{preset_request, BatchStream, Client, ClientConfig, ControlStream, Reply};
use torqued::server;
use torqued::wire::convert::FIELD_TRAILER;
use torqued::wire::proto::v1 as pb;

async fn start() -> (Client, tokio::sync::oneshot::Sender<()>) {
    let (listener, addr) = server::bind("127.0.0.1:0".parse().unwrap()).await.unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    let options = server::ServeOptions {
        limits: server::Limits {
            max_sessions: 16,
            max_sessions_per_principal: 16,
            ..Default::default()
        },
        ..Default::default()
    };
    tokio::spawn(server::serve_on(listener, options, async {
        let _ = stopped.await;
    }));
    let client = Client::connect(&ClientConfig::plaintext(format!("http://{addr}")))
        .await
        .unwrap();
    (client, stop)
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

/// Session i's state at step k: each session its own motion.
fn state(i: usize, k: u64) -> pb::StateSample {
    let t = k as f64 * 1e-3;
    let a = 0.1 * (i + 1) as f64;
    pb::StateSample {
        seq: k,
        t_s: t,
        q_rad: vec![a * t.sin(), -a * t, 0.05 * a, 0.3 * (2.0 * t).sin()],
        qd_rad_s: vec![a * t.cos(), -a, 0.0, 0.6 * (2.0 * t).cos()],
        restart: false,
    }
}

fn sample(session: u32, state: pb::StateSample) -> pb::BatchSample {
    pb::BatchSample {
        session,
        state: Some(state),
    }
}

async fn next(stream: &mut BatchStream) -> Vec<pb::BatchReply> {
    tokio::time::timeout(Duration::from_secs(20), stream.next())
        .await
        .expect("replies within 20 s")
        .unwrap()
        .expect("the stream is open")
}

/// The twin's answer to the same sample on its own Control stream.
async fn twin_step(twin: &mut ControlStream, s: &pb::StateSample) -> pb::TorqueCommand {
    match twin
        .step(s.seq, s.t_s, &s.q_rad, &s.qd_rad_s)
        .await
        .unwrap()
    {
        Reply::Torque(t) => t,
        Reply::Rejected(e) => panic!("the twin refused sample {}: {e:?}", s.seq),
    }
}

fn torque_of(r: &pb::BatchReply) -> &pb::TorqueCommand {
    match &r.reply {
        Some(pb::batch_reply::Reply::Torque(t)) => t,
        other => panic!("expected a torque, got {other:?}"),
    }
}

fn event_of(r: &pb::BatchReply) -> &pb::Event {
    match &r.reply {
        Some(pb::batch_reply::Reply::Event(e)) => e,
        other => panic!("expected an event, got {other:?}"),
    }
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// A minimum-jerk move that ends at `end_s`, so the trajectory-end event shows up mid-run (also
/// used by `frames.rs`).
pub(super) fn short_move(end_s: f64) -> pb::TrajectoryUpdate {
    pb::TrajectoryUpdate {
        trajectory: Some(pb::Trajectory {
            kind: Some(pb::trajectory::Kind::MinimumJerk(pb::MinimumJerk {
                from_rad: vec![0.0; 4],
                to_rad: vec![0.1, -0.1, 0.05, 0.2],
                start_s: 0.0,
                duration_s: end_s,
            })),
        }),
        mode: pb::UpdateMode::Replace as i32,
        splice_at_s: 0.0,
        blend_s: 0.0,
    }
}

#[tokio::test]
async fn each_session_of_a_batch_answers_as_its_own_stream_would_bit_for_bit() {
    let (mut client, _stop) = start().await;
    let n = 3;
    let mut ids = Vec::new();
    let mut twins = Vec::new();
    for _ in 0..n {
        ids.push(create(&mut client).await);
        let twin_id = create(&mut client).await;
        twins.push(client.open(&twin_id).await.unwrap());
    }
    let mut batch = client.open_batch(&ids).await.unwrap();
    let attached: Vec<_> = batch.sessions.iter().map(|s| s.id.clone()).collect();
    assert_eq!(
        attached, ids,
        "the sessions come back in the attach's order"
    );
    assert!(batch
        .sessions
        .iter()
        .all(|s| s.state == pb::SessionState::Attached as i32));
    // Session 1 (and its twin) gets a 50 ms move: its trajectory ends at step 50.
    batch.update_trajectory(1, short_move(0.05)).await.unwrap();
    twins[1].update_trajectory(short_move(0.05)).await.unwrap();
    let mut ends = Vec::new();
    for k in 0..120u64 {
        // In reverse order, to show the replies follow the batch's order, not the attach's.
        let samples: Vec<_> = (0..n)
            .rev()
            .map(|i| sample(i as u32, state(i, k)))
            .collect();
        let replies = batch.step(samples).await.unwrap();
        let mut torques = replies
            .iter()
            .filter(|r| matches!(r.reply, Some(pb::batch_reply::Reply::Torque(_))));
        for i in (0..n).rev() {
            let got = torques.next().expect("a torque per sample");
            assert_eq!(got.session, i as u32);
            let want = twin_step(&mut twins[i], &state(i, k)).await;
            let got = torque_of(got);
            assert_eq!(got.seq, k);
            assert_eq!(
                bits(&got.tau_nm),
                bits(&want.tau_nm),
                "session {i}, step {k}"
            );
            assert_eq!(got.deadline_s.to_bits(), want.deadline_s.to_bits());
            let (gd, wd) = (got.diagnostics.clone().unwrap(), want.diagnostics.unwrap());
            assert_eq!(bits(&gd.s), bits(&wd.s), "session {i}, step {k}");
            assert_eq!(bits(&gd.k_star), bits(&wd.k_star), "session {i}, step {k}");
        }
        for (pos, r) in replies.iter().enumerate() {
            if let Some(pb::batch_reply::Reply::Event(e)) = &r.reply {
                assert_eq!(e.kind, pb::EventKind::TrajectoryEnd as i32, "{e:?}");
                // Right after the torque it belongs to.
                assert_eq!(replies[pos - 1].session, r.session);
                torque_of(&replies[pos - 1]);
                ends.push((r.session, e.seq));
            }
        }
    }
    assert_eq!(
        ends,
        vec![(1, 50)],
        "one trajectory end, session 1's, at t = 50 ms"
    );
    // Ending the batch stream keeps every session: each re-attaches alone and carries on
    // exactly where its twin is.
    let (sender, mut inbound) = batch.split();
    drop(sender);
    // The client's side ended: the server ends its, giving the sessions back first.
    let end = tokio::time::timeout(Duration::from_secs(20), inbound.message()).await;
    assert!(
        end.unwrap().unwrap().is_none(),
        "no reply after the last batch"
    );
    for (i, id) in ids.iter().enumerate() {
        let info = client.get_session(id).await.unwrap();
        assert_eq!(info.samples, 120);
        let mut alone = client.open(id).await.unwrap();
        let s = state(i, 120);
        let got = match alone
            .step(s.seq, s.t_s, &s.q_rad, &s.qd_rad_s)
            .await
            .unwrap()
        {
            Reply::Torque(t) => t,
            Reply::Rejected(e) => panic!("{e:?}"),
        };
        let want = twin_step(&mut twins[i], &s).await;
        assert_eq!(
            bits(&got.tau_nm),
            bits(&want.tau_nm),
            "session {i} after re-attach"
        );
    }
}

#[tokio::test]
async fn a_bad_sample_is_refused_by_field_and_the_rest_of_its_batch_answered() {
    let (mut client, _stop) = start().await;
    let ids = vec![create(&mut client).await, create(&mut client).await];
    let twin_id = create(&mut client).await;
    let mut twin = client.open(&twin_id).await.unwrap();
    let mut batch = client.open_batch(&ids).await.unwrap();
    let mut short = state(1, 0);
    short.q_rad.pop();
    let replies = batch
        .step(vec![
            sample(0, state(0, 0)),
            sample(7, state(0, 0)),
            sample(1, short),
            pb::BatchSample {
                session: 1,
                state: None,
            },
        ])
        .await
        .unwrap();
    assert_eq!(replies.len(), 4, "{replies:?}");
    let want = twin_step(&mut twin, &state(0, 0)).await;
    assert_eq!(bits(&torque_of(&replies[0]).tau_nm), bits(&want.tau_nm));
    let refused: Vec<_> = replies[1..].iter().map(event_of).collect();
    assert!(refused
        .iter()
        .all(|e| e.kind == pb::EventKind::SampleRejected as i32));
    assert_eq!(replies[1].session, 7);
    assert_eq!(refused[0].field, "samples[1].session");
    assert!(
        refused[0].message.contains("carries 2"),
        "{}",
        refused[0].message
    );
    assert!(
        refused[1].field.starts_with("state.q_rad"),
        "{:?}",
        refused[1]
    );
    assert_eq!(refused[2].field, "samples[3].state");
    // The refusals changed nothing: session 1 takes its first sample now, as the twin would.
    let twin1_id = create(&mut client).await;
    let mut twin1 = client.open(&twin1_id).await.unwrap();
    let replies = batch.step(vec![sample(1, state(1, 0))]).await.unwrap();
    let want = twin_step(&mut twin1, &state(1, 0)).await;
    assert_eq!(bits(&torque_of(&replies[0]).tau_nm), bits(&want.tau_nm));
    let info = client.get_session(&ids[1]).await;
    assert!(info.is_ok());
    // An update for no session is refused, naming the field; an accepted one gets no reply.
    batch.update_trajectory(9, short_move(0.05)).await.unwrap();
    let replies = next(&mut batch).await;
    assert_eq!(replies.len(), 1);
    let e = event_of(&replies[0]);
    assert_eq!(e.kind, pb::EventKind::UpdateRejected as i32);
    assert_eq!(e.field, "trajectory.session");
    // An empty batch gets an empty answer: every SampleBatch is answered by one ReplyBatch.
    assert!(batch.step(Vec::new()).await.unwrap().is_empty());
}

/// Opens a ControlBatch stream whose first message is `first`; the server's refusal.
async fn refused(client: &mut Client, first: pb::batch_request::Msg) -> tonic::Status {
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    tx.send(pb::BatchRequest { msg: Some(first) })
        .await
        .unwrap();
    let opened = client
        .raw()
        .control_batch(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await;
    match opened {
        Err(status) => status,
        Ok(r) => {
            let mut inbound = r.into_inner();
            match inbound.message().await {
                Err(status) => status,
                Ok(m) => panic!("expected a refusal, got {m:?}"),
            }
        }
    }
}

fn attach(ids: &[String]) -> pb::batch_request::Msg {
    pb::batch_request::Msg::Attach(pb::BatchAttach {
        session_ids: ids.to_vec(),
    })
}

#[tokio::test]
async fn a_batch_attach_is_all_or_nothing_and_names_the_session_that_failed() {
    let (mut client, _stop) = start().await;
    let a = create(&mut client).await;
    let b = create(&mut client).await;
    let field = |s: &tonic::Status| {
        s.metadata()
            .get(FIELD_TRAILER)
            .map(|v| v.to_str().unwrap().to_string())
    };
    // Unknown, repeated, already attached elsewhere: refused, the index named.
    let s = refused(&mut client, attach(&[a.clone(), "f".repeat(32)])).await;
    assert_eq!(s.code(), Code::NotFound, "{s}");
    assert_eq!(field(&s).as_deref(), Some("attach.session_ids[1]"));
    let s = refused(&mut client, attach(&[a.clone(), b.clone(), a.clone()])).await;
    assert_eq!(s.code(), Code::InvalidArgument, "{s}");
    assert_eq!(field(&s).as_deref(), Some("attach.session_ids[2]"));
    assert!(s.message().contains("already named at [0]"), "{s}");
    let held = client.open(&b).await.unwrap();
    let s = refused(&mut client, attach(&[a.clone(), b.clone()])).await;
    assert_eq!(s.code(), Code::FailedPrecondition, "{s}");
    assert_eq!(field(&s).as_deref(), Some("attach.session_ids[1]"));
    drop(held);
    // None, too many, or no attach first.
    let s = refused(&mut client, attach(&[])).await;
    assert_eq!(s.code(), Code::InvalidArgument);
    assert_eq!(field(&s).as_deref(), Some("attach.session_ids"));
    let many: Vec<String> = (0..server::MAX_BATCH_SESSIONS + 1)
        .map(|i| format!("{i:032}"))
        .collect();
    let s = refused(&mut client, attach(&many)).await;
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().contains("1 to 64"), "{s}");
    let s = refused(
        &mut client,
        pb::batch_request::Msg::Samples(pb::SampleBatch {
            samples: vec![sample(0, state(0, 0))],
        }),
    )
    .await;
    assert_eq!(s.code(), Code::InvalidArgument);
    // Each refusal took nothing: `a` (taken first each time) is free, and so is `b` once its
    // Control stream ended; the two attach together now.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    let batch = loop {
        match client.open_batch(&[a.clone(), b.clone()]).await {
            Ok(batch) => break batch,
            // `b`'s Control stream ends on the server a moment after the client dropped it.
            Err(e) if tokio::time::Instant::now() < deadline => {
                let _ = e;
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
            Err(e) => panic!("{e}"),
        }
    };
    assert_eq!(batch.sessions.len(), 2);
    for id in [&a, &b] {
        let info = client.get_session(id).await.unwrap();
        assert_eq!(info.state, pb::SessionState::Attached as i32);
        assert_eq!(info.samples, 0);
    }
}

#[tokio::test]
async fn closing_one_session_ends_its_batch_stream_and_keeps_the_others() {
    let (mut client, _stop) = start().await;
    let ids = vec![create(&mut client).await, create(&mut client).await];
    let mut batch = client.open_batch(&ids).await.unwrap();
    batch
        .step(vec![sample(0, state(0, 0)), sample(1, state(1, 0))])
        .await
        .unwrap();
    client.close_session(&ids[1]).await.unwrap();
    let err = batch
        .step(vec![sample(0, state(0, 1))])
        .await
        .map(|_| ())
        .unwrap_err();
    let torqued::client::ClientError::Status(status) = err else {
        panic!("expected a status, got {err}");
    };
    assert_eq!(status.code(), Code::NotFound, "{status}");
    assert!(status.message().contains(&ids[1]), "{status}");
    // The closed one is gone; the other carries on from where it was, on a stream of its own.
    assert_eq!(
        client.get_session(&ids[1]).await.unwrap_err().code(),
        Code::NotFound
    );
    // The server lets go of the stream's state a moment after the client has its status.
    let deadline = tokio::time::Instant::now() + Duration::from_secs(20);
    let info = loop {
        let info = client.get_session(&ids[0]).await.unwrap();
        if info.state != pb::SessionState::Attached as i32 {
            break info;
        }
        assert!(
            tokio::time::Instant::now() < deadline,
            "still attached after 20 s"
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert_eq!(info.samples, 1);
    let mut alone = client.open(&ids[0]).await.unwrap();
    let s = state(0, 1);
    let reply = alone
        .step(s.seq, s.t_s, &s.q_rad, &s.qd_rad_s)
        .await
        .unwrap();
    assert!(matches!(reply, Reply::Torque(_)), "{reply:?}");
}
