//! The operator's endpoint of the agent, plain HTTP (loopback by default):
//!
//! | request | what |
//! |---|---|
//! | `GET /status` | JSON: phase, why it stopped, last refusal, link, cycle, misses, torques |
//! | `POST /arm` | ask for an arm (the answer is the status after the request is queued); needs `Authorization: Bearer <operator token>` |
//! | `POST /stop` | quick stop now |
//! | `GET /metrics` | Prometheus text: cycles, misses, stops, bus errors, jitter, round trip |
//!
//! `torqued edge status|arm|stop --agent HOST:PORT` are its clients ([`request`]). Every request
//! whose `Host` or `Origin` is not the endpoint itself is refused with 403 (a browser page on the
//! agent's host must not reach it); see [`crate::edge::operator_auth`].

use std::fmt::Write as _;
use std::io::{Read, Write};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;

use super::{Phase, Shared};
use crate::http::{not_found, reply};
use crate::telemetry::PROMETHEUS_TEXT;

/// The status as JSON.
pub fn status_json(shared: &Shared) -> String {
    let link = shared.link_up.load(Ordering::Acquire);
    let Some(r) = shared.report() else {
        return serde_json::json!({ "phase": "starting", "link_up": link }).to_string();
    };
    let stop = match r.phase {
        Phase::Stopped(why) => Some(why.to_string()),
        _ => None,
    };
    serde_json::json!({
        "phase": shared.phase_name(),
        "fault": shared.cycle_fault().map(|f| f.to_string()),
        "stop_reason": stop,
        "arm_refused": r.refusal.map(|x| x.to_string()),
        "link_up": link,
        "cycle": r.cycle,
        "misses": r.misses,
        "applied_nm": &r.applied_nm[..r.dof],
        "commanded_nm": &r.commanded_nm[..r.dof],
        "drive_state": (0..r.dof).map(|j| r.drive_state_name(j)).collect::<Vec<_>>(),
        "current_limited": (0..r.dof).map(|j| r.current_limited(j)).collect::<Vec<_>>(),
    })
    .to_string()
}

/// The metrics in the Prometheus text format.
pub fn metrics_text(shared: &Shared) -> String {
    let s = &shared.stats;
    let mut out = String::new();
    let counters = [
        ("torqued_edge_cycles_total", "cycles run", &s.cycles),
        (
            "torqued_edge_misses_total",
            "running cycles without a fresh torque",
            &s.misses,
        ),
        ("torqued_edge_stops_total", "quick stops", &s.stops),
        (
            "torqued_edge_bus_errors_total",
            "transport failures and unusable frames",
            &s.bus_errors,
        ),
        (
            "torqued_edge_overruns_total",
            "cycles that woke over half a period late",
            &s.overruns,
        ),
        (
            "torqued_edge_reconnects_total",
            "server links lost and retried",
            &s.reconnects,
        ),
    ];
    for (name, help, c) in counters {
        let _ = writeln!(
            out,
            "# HELP {name} {help}\n# TYPE {name} counter\n{name} {}",
            c.load(Ordering::Relaxed)
        );
    }
    let phase = shared.report().map(|r| match r.phase {
        _ if shared.cycle_fault().is_some() => 4,
        Phase::Disarmed => 0,
        Phase::Enabling => 1,
        Phase::Running => 2,
        Phase::Stopped(_) => 3,
    });
    let _ = writeln!(
        out,
        "# HELP torqued_edge_phase 0 disarmed, 1 enabling, 2 running, 3 stopped, 4 faulted, -1 starting\n\
         # TYPE torqued_edge_phase gauge\ntorqued_edge_phase {}",
        phase.unwrap_or(-1)
    );
    let _ = writeln!(
        out,
        "# HELP torqued_edge_link_up 1 while a Control stream is attached\n\
         # TYPE torqued_edge_link_up gauge\ntorqued_edge_link_up {}",
        u8::from(shared.link_up.load(Ordering::Acquire))
    );
    if let Some(r) = shared.report() {
        let _ = writeln!(
            out,
            "# HELP torqued_edge_current_limited 1 while the joint's drive limits its current \
             (statusword bit 11): the command was saturated by 0x3001.02\n\
             # TYPE torqued_edge_current_limited gauge"
        );
        for j in 0..r.dof {
            let _ = writeln!(
                out,
                "torqued_edge_current_limited{{joint=\"{j}\"}} {}",
                u8::from(r.current_limited(j))
            );
        }
    }
    s.jitter.render(
        "torqued_edge_cycle_lateness_seconds",
        "wake-up minus the scheduled cycle start",
        &mut out,
    );
    s.work.render(
        "torqued_edge_cycle_work_seconds",
        "the cycle's own work: read, update, write, feedback, publish",
        &mut out,
    );
    s.link_wake.render(
        "torqued_edge_link_wake_seconds",
        "the cycle published a state to the link sending it",
        &mut out,
    );
    s.round_trip.render(
        "torqued_edge_round_trip_seconds",
        "state sample sent to its torque received",
        &mut out,
    );
    let _ = writeln!(
        out,
        "# HELP torqued_edge_longest_miss_streak consecutive cycles without a fresh torque, at most\n\
         # TYPE torqued_edge_longest_miss_streak gauge\ntorqued_edge_longest_miss_streak {}",
        s.longest_miss_streak.load(Ordering::Relaxed)
    );
    out
}

/// Serves the endpoint until the task is dropped: `token` is the one `POST /arm` needs.
pub async fn serve(
    listener: tokio::net::TcpListener,
    shared: Arc<Shared>,
    token: crate::edge::operator_auth::OperatorToken,
) {
    use axum::http::{header, StatusCode};
    use axum::response::IntoResponse;
    use axum::routing::{get, post};
    let json = |s: &Shared| reply("application/json", status_json(s));
    let listen = match listener.local_addr() {
        Ok(a) => a,
        Err(e) => {
            tracing::error!(error = %e, "operator endpoint: no local address; not serving");
            return;
        }
    };
    let router = axum::Router::new()
        .route("/status", get(move |st: State| async move { json(&st.0) }))
        .route(
            "/arm",
            post(
                move |st: State, headers: axum::http::HeaderMap| async move {
                    let auth = headers
                        .get(header::AUTHORIZATION)
                        .and_then(|v| v.to_str().ok());
                    if !token.accepts(auth) {
                        return (
                            StatusCode::UNAUTHORIZED,
                            [(header::WWW_AUTHENTICATE, "Bearer")],
                            "arming needs the operator token: Authorization: Bearer <token> \
                         (`torqued edge arm` reads it from the agent's token file)\n",
                        )
                            .into_response();
                    }
                    st.0.request_arm();
                    json(&st.0)
                },
            ),
        )
        .route(
            "/stop",
            post(move |st: State| async move {
                st.0.request_stop();
                json(&st.0)
            }),
        )
        .route(
            "/metrics",
            get(|st: State| async move { reply(PROMETHEUS_TEXT, metrics_text(&st.0)) }),
        )
        .fallback(|| async { not_found("GET /status, POST /arm, POST /stop, GET /metrics\n") })
        .layer(axum::middleware::from_fn(
            move |req: axum::extract::Request, next: axum::middleware::Next| async move {
                let verdict = {
                    let h = |name| req.headers().get(name).and_then(|v| v.to_str().ok());
                    crate::edge::operator_auth::check_origin(
                        listen,
                        h(header::HOST),
                        h(header::ORIGIN),
                    )
                };
                match verdict {
                    Ok(()) => next.run(req).await,
                    Err(why) => (StatusCode::FORBIDDEN, format!("{why}\n")).into_response(),
                }
            },
        ))
        .with_state(shared);
    crate::http::serve(listener, router).await
}

/// The agent's state, as the handlers receive it.
type State = axum::extract::State<Arc<Shared>>;

/// One request to an agent's endpoint (blocking, 5 s limits), with the operator token if
/// given: the status line and the body.
pub fn request(
    agent: &str,
    method: &str,
    path: &str,
    token: Option<&str>,
) -> std::io::Result<(String, String)> {
    let addr = agent.parse::<std::net::SocketAddr>().map_err(|e| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("'{agent}': {e} (want HOST:PORT)"),
        )
    })?;
    let mut c = std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(5))?;
    c.set_read_timeout(Some(Duration::from_secs(5)))?;
    let auth = token.map_or(String::new(), |t| format!("authorization: Bearer {t}\r\n"));
    write!(
        c,
        "{method} {path} HTTP/1.1\r\nhost: {agent}\r\n{auth}content-length: 0\r\nconnection: close\r\n\r\n"
    )?;
    let mut text = String::new();
    c.read_to_string(&mut text)?;
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let status = head.lines().next().unwrap_or("").to_string();
    Ok((status, body.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::edge::operator_auth::OperatorToken;

    /// The endpoint on an ephemeral loopback port, with the token in `dir`.
    async fn endpoint(dir: &std::path::Path) -> (String, Arc<Shared>, OperatorToken) {
        let token = OperatorToken::create(&dir.join("t")).unwrap();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let shared = Shared::new();
        tokio::spawn(serve(listener, shared.clone(), token.clone()));
        (addr, shared, token)
    }

    /// A raw request with extra header lines, on a blocking thread.
    async fn raw(addr: &str, head: &str) -> String {
        let (addr, head) = (addr.to_string(), head.to_string());
        tokio::task::spawn_blocking(move || {
            let mut c = std::net::TcpStream::connect(&addr).unwrap();
            c.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            write!(c, "{head}content-length: 0\r\nconnection: close\r\n\r\n").unwrap();
            let mut text = String::new();
            c.read_to_string(&mut text).unwrap();
            text
        })
        .await
        .unwrap()
    }

    /// Before, any local process or browser page could arm with a bodiless POST.
    #[tokio::test]
    async fn arming_needs_the_operator_token_and_stopping_does_not() {
        let dir = crate::edge::operator_auth::tests::scratch_dir();
        let (addr, shared, token) = endpoint(dir.as_path()).await;
        let arms = || shared.arm_requests.load(Ordering::Acquire);
        let a = addr.clone();
        let (status, _) = tokio::task::spawn_blocking(move || request(&a, "POST", "/arm", None))
            .await
            .unwrap()
            .unwrap();
        assert!(status.contains(" 401 "), "{status}");
        let a = addr.clone();
        let (status, _) =
            tokio::task::spawn_blocking(move || request(&a, "POST", "/arm", Some("wrong")))
                .await
                .unwrap()
                .unwrap();
        assert!(status.contains(" 401 "), "{status}");
        assert_eq!(arms(), 0, "a refused arm changes nothing");
        let (a, t) = (addr.clone(), token.as_str().to_string());
        let (status, _) =
            tokio::task::spawn_blocking(move || request(&a, "POST", "/arm", Some(&t)))
                .await
                .unwrap()
                .unwrap();
        assert!(status.contains(" 200 "), "{status}");
        assert_eq!(arms(), 1);
        let a = addr.clone();
        let (status, _) = tokio::task::spawn_blocking(move || request(&a, "POST", "/stop", None))
            .await
            .unwrap()
            .unwrap();
        assert!(status.contains(" 200 "), "{status}");
        assert_eq!(shared.stop_requests.load(Ordering::Acquire), 1);
    }

    /// Before, a page on any origin (or a rebound DNS name) reached the endpoint.
    #[tokio::test]
    async fn a_foreign_origin_or_host_is_refused_even_with_the_token() {
        let dir = crate::edge::operator_auth::tests::scratch_dir();
        let (addr, shared, token) = endpoint(dir.as_path()).await;
        let t = token.as_str();
        for head in [
            format!("POST /arm HTTP/1.1\r\nhost: {addr}\r\norigin: http://evil.example\r\nauthorization: Bearer {t}\r\n"),
            format!("POST /arm HTTP/1.1\r\nhost: evil.example\r\nauthorization: Bearer {t}\r\n"),
            format!("POST /stop HTTP/1.1\r\nhost: {addr}\r\norigin: null\r\n"),
            "GET /status HTTP/1.1\r\nhost: rebound.example:80\r\n".to_string(),
        ] {
            let answer = raw(&addr, &head).await;
            assert!(answer.starts_with("HTTP/1.1 403"), "{head:?}: {answer}");
        }
        assert_eq!(shared.arm_requests.load(Ordering::Acquire), 0);
        assert_eq!(shared.stop_requests.load(Ordering::Acquire), 0);
        let same = format!("POST /arm HTTP/1.1\r\nhost: {addr}\r\norigin: http://{addr}\r\nauthorization: Bearer {t}\r\n");
        assert!(raw(&addr, &same).await.starts_with("HTTP/1.1 200"));
    }
}
