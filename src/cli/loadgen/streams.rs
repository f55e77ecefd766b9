//! The load itself: paced state samples (or echo payloads) on N streams, one pacing thread on an
//! absolute schedule, a sender and a reader task per stream, RTTs against each seq's send time.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use hdrhistogram::Histogram;
use prost::Message;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use torqued::client::{preset_request, Client};
use torqued::wire::proto::v1 as pb;

use super::report::{histogram, Phase};
use super::server_child::{cpu_s_of, ServerChild};

/// The sample sent at step k: the benchmark sinusoid with a small tracking error.
pub(super) fn sample(k: u64, period_s: f64) -> (f64, [f64; 4], [f64; 4]) {
    let t = k as f64 * period_s;
    let w = 2.0 * std::f64::consts::PI * 0.25;
    let amp = [0.5, 0.4, 0.6, 0.8];
    let q = std::array::from_fn(|j| amp[j] * (w * t).sin() + 0.01 * (3.0 * t + j as f64).sin());
    let qd = std::array::from_fn(|j| amp[j] * w * (w * t).cos());
    (t, q, qd)
}

/// Send times of one stream, nanoseconds since the phase's start (0 = not sent).
pub(super) fn send_log(n: u64) -> Arc<Vec<AtomicU64>> {
    Arc::new((0..n).map(|_| AtomicU64::new(0)).collect())
}

pub(super) struct StreamResult {
    pub(super) rtt: Histogram<u64>,
    pub(super) received: u64,
    pub(super) late: u64,
    pub(super) reordered: u64,
    pub(super) rejected: u64,
}

impl StreamResult {
    pub(super) fn new() -> Self {
        Self {
            rtt: histogram(),
            received: 0,
            late: 0,
            reordered: 0,
            rejected: 0,
        }
    }

    /// `count` answers that took `rtt_ns` (late when longer than `period`).
    pub(super) fn answered(&mut self, rtt_ns: u64, count: u64, period: Duration) -> Result<()> {
        self.rtt
            .record_n(rtt_ns, count)
            .context("recording an RTT")?;
        if rtt_ns > period.as_nanos() as u64 {
            self.late += count;
        }
        self.received += count;
        Ok(())
    }
}

/// A phase of blocking streams (the floor's ping-pongs, the framed streams): each stream on a
/// thread of its own running `stream` over its connection, ticked by one pacing thread on the
/// gRPC phases' schedule. Each connection comes with the samples a tick sends on it (1, or a
/// batch's sessions). `server_pid`: whose CPU to count over the ticks.
pub(super) fn threaded_phase<C: Send + 'static>(
    conns: Vec<(C, u64)>,
    n: u64,
    period: Duration,
    server_pid: Option<&str>,
    stream: fn(C, Instant, Duration, mpsc::UnboundedReceiver<u64>) -> Result<StreamResult>,
) -> Result<Phase> {
    let epoch = Instant::now();
    let mut ticks = Vec::with_capacity(conns.len());
    let workers: Vec<_> = conns
        .into_iter()
        .map(|(c, per_tick)| {
            let (tx, rx) = mpsc::unbounded_channel();
            ticks.push(tx);
            (
                std::thread::spawn(move || stream(c, epoch, period, rx)),
                per_tick,
            )
        })
        .collect();
    let start = Instant::now() + Duration::from_millis(5);
    let server_cpu = || server_pid.and_then(cpu_s_of);
    let (cpu0, own0) = (server_cpu(), cpu_s_of("self"));
    pace(start, period, n, ticks);
    let mut total = Phase::empty();
    for (w, per_tick) in workers {
        let r = w
            .join()
            .map_err(|_| anyhow::anyhow!("a stream thread panicked"))??;
        total.add(&r, n * per_tick)?;
    }
    total.elapsed = start.elapsed();
    total.server_cpu_s = server_cpu().zip(cpu0).map(|(b, a)| b - a);
    total.own_cpu_s = cpu_s_of("self").zip(own0).map(|(b, a)| b - a);
    Ok(total)
}

/// One message of answers: the tick it answers and how many of its samples were answered with a
/// torque and how many refused (1 and 0 for a single session's torque; a batch's counts).
pub(super) struct Answer {
    pub(super) seq: u64,
    pub(super) accepted: u64,
    pub(super) rejected: u64,
}

impl Answer {
    fn one(seq: u64, accepted: bool) -> Self {
        Self {
            seq,
            accepted: u64::from(accepted),
            rejected: u64::from(!accepted),
        }
    }
}

/// A stream of answers, `None` at its end.
pub(super) trait Replies {
    async fn next_reply(&mut self) -> Result<Option<Answer>, tonic::Status>;
}

pub(super) struct ControlReplies(tonic::Streaming<pb::ControlResponse>);

impl Replies for ControlReplies {
    async fn next_reply(&mut self) -> Result<Option<Answer>, tonic::Status> {
        loop {
            match self.0.message().await?.and_then(|m| m.msg) {
                None => return Ok(None),
                Some(pb::control_response::Msg::Torque(t)) => {
                    return Ok(Some(Answer::one(t.seq, true)))
                }
                Some(pb::control_response::Msg::Event(e))
                    if e.kind == pb::EventKind::SampleRejected as i32 =>
                {
                    return Ok(Some(Answer::one(e.seq, false)))
                }
                Some(_) => continue,
            }
        }
    }
}

pub(super) struct BatchReplies(tonic::Streaming<pb::BatchResponse>);

impl Replies for BatchReplies {
    async fn next_reply(&mut self) -> Result<Option<Answer>, tonic::Status> {
        loop {
            let Some(pb::batch_response::Msg::Replies(batch)) =
                self.0.message().await?.and_then(|m| m.msg)
            else {
                return Ok(None);
            };
            let mut answer = Answer {
                seq: 0,
                accepted: 0,
                rejected: 0,
            };
            for r in &batch.replies {
                match &r.reply {
                    Some(pb::batch_reply::Reply::Torque(t)) => {
                        answer.seq = t.seq;
                        answer.accepted += 1;
                    }
                    Some(pb::batch_reply::Reply::Event(e))
                        if e.kind == pb::EventKind::SampleRejected as i32 =>
                    {
                        answer.seq = e.seq;
                        answer.rejected += 1;
                    }
                    _ => {}
                }
            }
            if answer.accepted + answer.rejected > 0 {
                return Ok(Some(answer));
            }
        }
    }
}

/// Echo replies, each counted as the `samples` samples its payload stands for (a batch's worth
/// in a `--batch` run, so the two phases' histograms weigh alike).
pub(super) struct EchoReplies {
    inbound: tonic::Streaming<pb::EchoResponse>,
    samples: u64,
}

impl Replies for EchoReplies {
    async fn next_reply(&mut self) -> Result<Option<Answer>, tonic::Status> {
        Ok(self.inbound.message().await?.map(|m| Answer {
            seq: seq_of(&m.payload),
            accepted: self.samples,
            rejected: 0,
        }))
    }
}

/// The seq an echo payload carries in its first 8 bytes.
pub(super) fn seq_of(payload: &[u8]) -> u64 {
    let mut seq = [0u8; 8];
    let len = payload.len().min(8);
    seq[..len].copy_from_slice(&payload[..len]);
    u64::from_le_bytes(seq)
}

/// Reads replies until every one of `n` ticks × `per_tick` samples was answered or the stream
/// went quiet for 2 s after the last send. Each answered sample's RTT is recorded (a batch's
/// samples share one).
pub(super) async fn read_replies(
    replies: &mut impl Replies,
    n: u64,
    per_tick: u64,
    sent_at: &[AtomicU64],
    start: Instant,
    period: Duration,
    done_sending: &tokio::sync::Notify,
) -> Result<StreamResult> {
    let mut r = StreamResult::new();
    let mut expected = 0u64;
    let mut sending = true;
    while r.received + r.rejected < n * per_tick {
        let reply = if sending {
            tokio::select! {
                m = replies.next_reply() => m,
                _ = done_sending.notified() => { sending = false; continue; }
            }
        } else {
            match tokio::time::timeout(Duration::from_secs(2), replies.next_reply()).await {
                Ok(m) => m,
                Err(_) => break,
            }
        };
        let Some(Answer {
            seq,
            accepted,
            rejected,
        }) = reply?
        else {
            break;
        };
        let now = start.elapsed().as_nanos() as u64;
        let Some(t0) = sent_at.get(seq as usize).map(|a| a.load(Ordering::Acquire)) else {
            bail!("the server answered seq {seq}, which was never sent");
        };
        if seq != expected {
            r.reordered += 1;
        }
        expected = seq + 1;
        r.rejected += rejected;
        if accepted == 0 {
            continue;
        }
        r.answered(now.saturating_sub(t0).max(1), accepted, period)?;
    }
    Ok(r)
}

/// Sends the ticks of every stream from one thread: tick k of stream i of m is due at
/// t0 + (k + i/m)·period (an absolute schedule: a late wake-up does not lower the rate). A thread
/// with `std::thread::sleep` paces to tens of microseconds; tokio's timer has 1 ms ticks, which
/// would send every stream's sample in one burst per millisecond.
pub(super) fn pace(t0: Instant, period: Duration, n: u64, ticks: Vec<mpsc::UnboundedSender<u64>>) {
    let m = ticks.len() as f64;
    for k in 0..n {
        for (i, tx) in ticks.iter().enumerate() {
            let due = t0 + period.mul_f64(k as f64 + i as f64 / m);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
            let _ = tx.send(k);
        }
    }
}

/// What a stream task is given: its ticks, the phase's clock, and the barrier at which every
/// stream is ready before the pacing starts.
pub(super) struct StreamCtx {
    pub(super) n: u64,
    pub(super) epoch: Instant,
    pub(super) period: Duration,
    pub(super) ticks: mpsc::UnboundedReceiver<u64>,
    pub(super) ready: Arc<tokio::sync::Barrier>,
}

/// Logs the send time of tick k: nanoseconds since the epoch (0 means never sent).
pub(super) fn log_send(sent_at: &[AtomicU64], k: u64, epoch: Instant) {
    sent_at[k as usize].store(epoch.elapsed().as_nanos().max(1) as u64, Ordering::Release);
}

/// How long a stream may take to open before the run gives up on it.
const OPEN_LIMIT: Duration = Duration::from_secs(10);

/// `open` within [`OPEN_LIMIT`]: a server that takes fewer streams per connection than share
/// one (`--connections`) keeps the rest waiting for a free slot, which would hang the run.
async fn within_open_limit<T>(open: impl std::future::Future<Output = Result<T>>) -> Result<T> {
    match tokio::time::timeout(OPEN_LIMIT, open).await {
        Ok(r) => r,
        Err(_) => bail!(
            "a stream did not open within {} s: does the server take fewer concurrent streams \
             per connection than --sessions/--connections? (server.max_streams_per_connection)",
            OPEN_LIMIT.as_secs()
        ),
    }
}

pub(super) async fn control_stream(mut client: Client, ctx: StreamCtx) -> Result<StreamResult> {
    let StreamCtx {
        n,
        epoch,
        period,
        ticks,
        ready,
    } = ctx;
    let opened = async {
        let id = create_session(&mut client, period).await?;
        let stream = client.open(&id).await.context("opening Control")?;
        anyhow::Ok((id, stream))
    };
    let opened = within_open_limit(opened).await;
    // Every stream passes the barrier, ready or not, so that a failure cannot hang the others.
    ready.wait().await;
    let (id, stream) = opened?;
    let (sender, inbound) = stream.split();
    let period_s = period.as_secs_f64();
    let send = move |k| {
        let (sender, (t, q, qd)) = (sender.clone(), sample(k, period_s));
        async move { sender.send_state(k, t, &q, &qd).await.is_ok() }
    };
    let clock = (n, epoch, period);
    let result = drive(ticks, clock, 1, &mut ControlReplies(inbound), send).await;
    let _ = client.close_session(&id).await;
    result
}

/// Sends a message per tick (`send(k)` builds it, its future sends it: false once the stream
/// is gone), logging each send time just before it goes, and reads the answers of
/// `per_tick` samples each. `send`, holding the stream's sender, is kept until every answer is
/// in, so the stream stays open while they arrive.
async fn drive<F, Fut>(
    mut ticks: mpsc::UnboundedReceiver<u64>,
    (n, epoch, period): (u64, Instant, Duration),
    per_tick: u64,
    replies: &mut impl Replies,
    mut send: F,
) -> Result<StreamResult>
where
    F: FnMut(u64) -> Fut + Send + 'static,
    Fut: std::future::Future<Output = bool> + Send,
{
    let sent_at = send_log(n);
    let done = Arc::new(tokio::sync::Notify::new());
    let (log, notify) = (sent_at.clone(), done.clone());
    let sending = tokio::spawn(async move {
        while let Some(k) = ticks.recv().await {
            let sent = send(k);
            log_send(&log, k, epoch);
            if !sent.await {
                break;
            }
        }
        notify.notify_one();
        send
    });
    let result = read_replies(replies, n, per_tick, &sent_at, epoch, period, &done).await;
    drop(sending.await.context("the sender task")?);
    result
}

/// A session as loadgen drives it: the paper-sim preset at the run's period.
pub(super) async fn create_session(client: &mut Client, period: Duration) -> Result<String> {
    let mut req = preset_request("paper-sim");
    req.control_period_s = period.as_secs_f64();
    Ok(client
        .create_session(req)
        .await
        .context("CreateSession")?
        .session
        .context("CreateSession returned no session")?
        .id)
}

/// One tick's samples for `sessions` sessions on a ControlBatch stream (the same sample for
/// each: what matters here is the bytes and the steps, not the trajectories).
pub(super) fn batch_samples(sessions: usize, k: u64, period_s: f64) -> Vec<pb::BatchSample> {
    let (t, q, qd) = sample(k, period_s);
    (0..sessions as u32)
        .map(|session| pb::BatchSample {
            session,
            state: Some(pb::StateSample {
                seq: k,
                t_s: t,
                q_rad: q.to_vec(),
                qd_rad_s: qd.to_vec(),
                restart: false,
            }),
        })
        .collect()
}

/// `sessions` sessions on one ControlBatch stream: a message of samples per tick.
pub(super) async fn batch_stream(
    mut client: Client,
    sessions: usize,
    ctx: StreamCtx,
) -> Result<StreamResult> {
    let StreamCtx {
        n,
        epoch,
        period,
        ticks,
        ready,
    } = ctx;
    let opened = async {
        let mut ids = Vec::with_capacity(sessions);
        for _ in 0..sessions {
            ids.push(create_session(&mut client, period).await?);
        }
        let stream = client
            .open_batch(&ids)
            .await
            .context("opening ControlBatch")?;
        anyhow::Ok((ids, stream))
    };
    let opened = within_open_limit(opened).await;
    ready.wait().await;
    let (ids, stream) = opened?;
    let (sender, inbound) = stream.split();
    let period_s = period.as_secs_f64();
    let send = move |k| {
        let (sender, samples) = (sender.clone(), batch_samples(sessions, k, period_s));
        async move { sender.send_samples(samples).await.is_ok() }
    };
    let clock = (n, epoch, period);
    let per_tick = sessions as u64;
    let result = drive(ticks, clock, per_tick, &mut BatchReplies(inbound), send).await;
    for id in &ids {
        let _ = client.close_session(id).await;
    }
    result
}

/// EchoStream with payloads the size of what the control phase sends per tick: a state sample,
/// or a batch of `sessions` of them.
pub(super) async fn echo_stream(
    mut client: Client,
    sessions: usize,
    batch: bool,
    ctx: StreamCtx,
) -> Result<StreamResult> {
    let StreamCtx {
        n,
        epoch,
        period,
        ticks,
        ready,
    } = ctx;
    // The same bytes a tick's message takes on the wire.
    let period_s = period.as_secs_f64();
    let payload = if batch {
        pb::BatchRequest {
            msg: Some(pb::batch_request::Msg::Samples(pb::SampleBatch {
                samples: batch_samples(sessions, 1, period_s),
            })),
        }
        .encode_to_vec()
    } else {
        let (t, q, qd) = sample(1, period_s);
        pb::ControlRequest {
            msg: Some(pb::control_request::Msg::State(pb::StateSample {
                seq: 1,
                t_s: t,
                q_rad: q.to_vec(),
                qd_rad_s: qd.to_vec(),
                restart: false,
            })),
        }
        .encode_to_vec()
    };
    let (tx, rx) = mpsc::channel::<pb::EchoRequest>(256);
    let opened = within_open_limit(async {
        client
            .raw()
            .echo_stream(ReceiverStream::new(rx))
            .await
            .context("opening EchoStream")
    })
    .await;
    ready.wait().await;
    let inbound = opened?.into_inner();
    let send = move |k: u64| {
        // The seq rides in the first 8 bytes (an encoded sample is longer than that).
        let mut p = payload.clone();
        p[..8].copy_from_slice(&k.to_le_bytes());
        let tx = tx.clone();
        async move { tx.send(pb::EchoRequest { payload: p }).await.is_ok() }
    };
    let samples = sessions as u64;
    let clock = (n, epoch, period);
    drive(
        ticks,
        clock,
        samples,
        &mut EchoReplies { inbound, samples },
        send,
    )
    .await
}

/// What a phase's streams carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Load {
    /// EchoStream, payloads the size of the control phase's messages.
    Echo { batch: bool },
    /// A Control stream per session.
    Control,
    /// A ControlBatch stream per connection, carrying its sessions.
    Batch,
}

/// A connection and the client thread it was opened on, where its streams run too.
#[derive(Clone)]
pub(super) struct Connection {
    pub(super) client: Client,
    pub(super) runtime: tokio::runtime::Handle,
}

/// One stream of a phase: its connection and how many sessions it carries (1 unless batched).
#[derive(Clone)]
pub(super) struct StreamPlan {
    pub(super) conn: Connection,
    pub(super) sessions: usize,
}

/// Runs one phase on every stream at once.
pub(super) async fn phase(
    streams: &[StreamPlan],
    load: Load,
    n: u64,
    period: Duration,
    server: Option<&ServerChild>,
) -> Result<Phase> {
    let epoch = Instant::now();
    let ready = Arc::new(tokio::sync::Barrier::new(streams.len() + 1));
    let mut ticks = Vec::with_capacity(streams.len());
    let tasks: Vec<_> = streams
        .iter()
        .map(|plan| {
            let (tx, rx) = mpsc::unbounded_channel();
            ticks.push(tx);
            let ctx = StreamCtx {
                n,
                epoch,
                period,
                ticks: rx,
                ready: ready.clone(),
            };
            let (c, sessions) = (plan.conn.client.clone(), plan.sessions);
            // On the connection's thread: the stream's tasks and its HTTP/2 task share it.
            let task = plan.conn.runtime.spawn(async move {
                match load {
                    Load::Echo { batch } => echo_stream(c, sessions, batch, ctx).await,
                    Load::Control => control_stream(c, ctx).await,
                    Load::Batch => batch_stream(c, sessions, ctx).await,
                }
            });
            (task, sessions as u64)
        })
        .collect();
    // Sessions are created and attached before the clock starts.
    ready.wait().await;
    let start = Instant::now() + Duration::from_millis(5);
    let cpu0 = server.and_then(ServerChild::cpu_s);
    let own0 = cpu_s_of("self");
    let pacer = std::thread::spawn(move || pace(start, period, n, ticks));
    let mut total = Phase::empty();
    for (t, sessions) in tasks {
        let r = t.await.context("a stream task")??;
        total.add(&r, n * sessions)?;
    }
    total.elapsed = start.elapsed();
    if pacer.join().is_err() {
        bail!("the pacing thread panicked");
    }
    total.server_cpu_s = server
        .and_then(ServerChild::cpu_s)
        .zip(cpu0)
        .map(|(b, a)| b - a);
    total.own_cpu_s = cpu_s_of("self").zip(own0).map(|(b, a)| b - a);
    Ok(total)
}
