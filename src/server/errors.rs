//! Every gRPC error the server answers, counted once by its code in `torqued_errors_total`.
//!
//! The count is taken at the transport, not in the handlers: a tower layer around all of the
//! server's services reads the `grpc-status` each response ends with — in the response headers
//! for a call refused before it started (bad token, bad argument, unknown method: tonic's
//! "trailers-only" reply), or in the trailers of a stream that ends with an error (a Control
//! stream ended by the server's shutdown, a Watch that fails). So ControlService,
//! ExperimentService, AgentService, the interceptor and tonic's own refusals are counted alike,
//! and no handler has to remember to.
//!
//! What a refusal says is the handler's business: `wire::convert::FieldError` becomes
//! INVALID_ARGUMENT with `field: reason` (`impl From<FieldError> for Status`), store failures
//! become INTERNAL ([`store`]).

use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use http_body::Frame;
use tonic::body::Body;
use tonic::codegen::http::{HeaderMap, Request, Response};
use tonic::codegen::Service;
use tonic::Status;

use crate::experiment::store::StoreError;
use crate::telemetry::Metrics;

/// A store failure as the client sees it: INTERNAL with the store's message (logged here, the
/// one place that sees it).
pub fn store(e: StoreError) -> Status {
    tracing::error!(error = %e, "experiment store");
    Status::internal(e.to_string())
}

/// The layer: wrap the server's routes with it (`Server::builder().layer(…)`).
#[derive(Clone)]
pub struct CountErrorsLayer {
    metrics: Arc<Metrics>,
}

impl CountErrorsLayer {
    pub fn new(metrics: Arc<Metrics>) -> Self {
        Self { metrics }
    }
}

impl<S> tower::Layer<S> for CountErrorsLayer {
    type Service = CountErrors<S>;
    fn layer(&self, inner: S) -> Self::Service {
        CountErrors {
            inner,
            metrics: self.metrics.clone(),
        }
    }
}

/// The layer's service.
#[derive(Clone)]
pub struct CountErrors<S> {
    inner: S,
    metrics: Arc<Metrics>,
}

/// The code of a `grpc-status` header, if there is one and it is not OK.
fn error_code(headers: &HeaderMap) -> Option<tonic::Code> {
    let code = headers
        .get("grpc-status")?
        .to_str()
        .ok()?
        .parse::<i32>()
        .ok()?;
    (code != 0).then(|| tonic::Code::from_i32(code))
}

impl<S, ReqBody> Service<Request<ReqBody>> for CountErrors<S>
where
    S: Service<Request<ReqBody>, Response = Response<Body>>,
    S::Future: Send + 'static,
{
    type Response = Response<Body>;
    type Error = S::Error;
    type Future =
        Pin<Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Request<ReqBody>) -> Self::Future {
        let metrics = self.metrics.clone();
        let response = self.inner.call(req);
        Box::pin(async move {
            let response = response.await?;
            if let Some(code) = error_code(response.headers()) {
                // Trailers-only: the call ended before any message; the body carries nothing.
                metrics.count_error(code);
                return Ok(response);
            }
            Ok(response.map(|body| {
                Body::new(CountingBody {
                    inner: body,
                    metrics,
                })
            }))
        })
    }
}

/// A response body that counts the error its trailers end with.
struct CountingBody {
    inner: Body,
    metrics: Arc<Metrics>,
}

impl http_body::Body for CountingBody {
    type Data = bytes::Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled {
            if let Some(code) = frame.trailers_ref().and_then(error_code) {
                self.metrics.count_error(code);
            }
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}
