//! `torqued.v1.ExperimentService`: the experiment queue over gRPC. Every store call runs on a
//! blocking thread; a caller sees only its own experiments (others are NOT_FOUND, so ids do not
//! leak) unless its principal is an admin.

use std::collections::HashSet;
use std::path::PathBuf;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use futures_util::Stream;
use tonic::{Request, Response, Status};

use crate::experiment::scheduler::Queue;
use crate::experiment::store::{ListFilter, Record, State, StoreError};
use crate::experiment::store::{PgStore, SqliteStore, Store};
use crate::experiment::{self, plan, series};
use crate::wire::proto::v1 as pb;
use crate::wire::proto::v1::experiment_service_server::{
    ExperimentService, ExperimentServiceServer,
};

use super::auth::{principal_of, Principal};
use super::quota::Quota;
use crate::wire::MAX_MESSAGE_BYTES;

/// Where the experiment queue lives.
#[derive(Debug, Clone, PartialEq)]
pub enum Storage {
    /// SQLite and the series files in a directory (one server).
    Sqlite { data_dir: PathBuf },
    /// PostgreSQL (several replicas share the queue); `lease`: how long a replica's claim lasts
    /// without progress before another may take the experiment over.
    Postgres { url: String, lease: Duration },
}

/// How `torqued serve` runs experiments.
#[derive(Debug, Clone, PartialEq)]
pub struct ExperimentOptions {
    pub storage: Storage,
    /// Simulated experiments run at once.
    pub workers: usize,
    /// Principals that see and cancel every experiment.
    pub admins: Vec<String>,
    /// The server's margin on a run's timeout on an arm, on top of the run's plan and twice the
    /// agent's own margin ([`crate::wire::run_timing`]).
    pub arm_run_margin: Duration,
    /// Who may register and use which arm (`[[arms]]`).
    pub arms: super::arms::ArmAccess,
    /// What one principal may hold at once.
    pub limits: ExperimentLimits,
}

/// What one principal may hold at once (`[experiments] max_queued_per_principal`,
/// `max_watches_per_principal`); RESOURCE_EXHAUSTED beyond.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExperimentLimits {
    /// Experiments queued (not yet started), its submissions in flight included.
    pub max_queued_per_principal: usize,
    /// Watch streams open.
    pub max_watches_per_principal: usize,
}

impl Default for ExperimentLimits {
    fn default() -> Self {
        Self {
            max_queued_per_principal: 100,
            max_watches_per_principal: 16,
        }
    }
}

/// Opens the store the options name (blocking), with what it recovered (SQLite) — a
/// description for the log.
pub fn open_store(o: &ExperimentOptions) -> Result<(Arc<dyn Store>, String), StoreError> {
    match &o.storage {
        Storage::Sqlite { data_dir } => {
            let (store, r) = SqliteStore::open(data_dir)?;
            let what = format!(
                "SQLite in {}; recovered: requeued {:?}, interrupted {:?}, cancelled {:?}",
                data_dir.display(),
                r.requeued,
                r.interrupted,
                r.cancelled
            );
            Ok((Arc::new(store), what))
        }
        Storage::Postgres { url, lease } => {
            let store = PgStore::connect(url, *lease)?;
            let what = format!(
                "PostgreSQL (replica {}, lease {lease:?}); experiments whose lease runs out are taken over",
                store.replica()
            );
            Ok((Arc::new(store), what))
        }
    }
}

/// The service; `queue` is `None` when the server has no data directory.
#[derive(Clone)]
pub struct Experiments {
    queue: Option<Arc<Queue>>,
    admins: Arc<HashSet<String>>,
    /// Who may submit to which arm.
    arms: Arc<super::arms::ArmAccess>,
    /// Submissions in flight per principal (counted with its queued experiments).
    submitting: Quota,
    /// Watch streams open per principal.
    watches: Quota,
}

const CHUNK_BYTES: usize = 64 * 1024;
/// How often a Watch reads the experiment again, announced or not.
const WATCH_POLL: Duration = Duration::from_secs(1);

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, StoreError> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| Status::internal(format!("experiment store task: {e}")))?
        .map_err(super::errors::store)
}

impl Experiments {
    pub fn new(
        queue: Option<Arc<Queue>>,
        admins: Vec<String>,
        arms: Arc<super::arms::ArmAccess>,
        limits: ExperimentLimits,
    ) -> Self {
        Self {
            queue,
            admins: Arc::new(admins.into_iter().collect()),
            arms,
            submitting: Quota::new(
                "queued experiments (with submissions in flight)",
                limits.max_queued_per_principal,
            ),
            watches: Quota::new("Watch streams", limits.max_watches_per_principal),
        }
    }

    pub fn into_server(self) -> ExperimentServiceServer<Self> {
        ExperimentServiceServer::new(self)
            .max_decoding_message_size(MAX_MESSAGE_BYTES)
            .max_encoding_message_size(MAX_MESSAGE_BYTES)
    }

    fn queue(&self) -> Result<&Arc<Queue>, Status> {
        self.queue.as_ref().ok_or_else(|| {
            Status::failed_precondition(
                "experiments are off on this server: start torqued serve with --data-dir DIR (or [experiments] data_dir)",
            )
        })
    }

    fn is_admin(&self, who: &Principal) -> bool {
        self.admins.contains(who.as_str())
    }

    /// The experiment, if the caller may see it.
    async fn visible(&self, who: &Principal, id: &str) -> Result<Record, Status> {
        if id.is_empty() {
            return Err(Status::invalid_argument("experiment_id: required"));
        }
        let q = self.queue()?.clone();
        let key = id.to_string();
        let rec = blocking(move || q.store.get(&key)).await?;
        match rec {
            Some(r) if r.owner == who.as_str() || self.is_admin(who) => Ok(r),
            _ => Err(Status::not_found(format!(
                "experiment_id: no experiment '{id}'"
            ))),
        }
    }
}

type WatchStream = Pin<Box<dyn Stream<Item = Result<pb::Experiment, Status>> + Send>>;
type SeriesStream = Pin<Box<dyn Stream<Item = Result<pb::SeriesChunk, Status>> + Send>>;

#[tonic::async_trait]
impl ExperimentService for Experiments {
    async fn submit(
        &self,
        request: Request<pb::SubmitExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        let who = principal_of(&request)?;
        let q = self.queue()?.clone();
        let spec = request
            .into_inner()
            .spec
            .ok_or_else(|| Status::invalid_argument("spec: required"))?;
        let p = plan::plan(&spec).map_err(|e| Status::invalid_argument(e.to_string()))?;
        if let plan::Target::Arm(arm) = &p.target {
            self.arms.may_submit(arm, &who, self.is_admin(&who))?;
        }
        // Checked here, not in the plan: experiments stored before the bound still run.
        if !(plan::MIN_PRIORITY..=plan::MAX_PRIORITY).contains(&spec.priority) {
            return Err(Status::invalid_argument(format!(
                "spec.priority: must be in [{}, {}], got {}",
                plan::MIN_PRIORITY,
                plan::MAX_PRIORITY,
                spec.priority
            )));
        }
        let runs = p.runs_total() as u32;
        // Held until the experiment is stored: with the queued ones counted by the store, a
        // principal's burst of submissions cannot pass the limit between count and insert.
        let _submitting = self.submitting.take(&who)?;
        let max_queued = self.submitting.max();
        let in_flight = self.submitting.held(&who);
        let store = q.store.clone();
        let owner = who.as_str().to_string();
        let queued = blocking(move || {
            store.list(&ListFilter {
                state: Some(State::Queued),
                target: None,
                owner: Some(owner),
                before_seq: None,
                limit: max_queued as u32 + 1,
            })
        })
        .await?
        .len();
        // (`in_flight` counts this submission too.)
        if queued + in_flight > max_queued {
            return Err(Status::resource_exhausted(format!(
                "spec: principal '{who}' already has {queued} experiments queued, the most one principal may have is {max_queued}; wait for some to start, or cancel some"
            )));
        }
        let store = q.store.clone();
        let rec = blocking(move || store.submit(who.as_str(), &spec, runs)).await?;
        tracing::info!(id = %rec.id, owner = %rec.owner, name = %rec.spec.name, runs, "experiment queued");
        q.wake.notify_waiters();
        Ok(Response::new(rec.to_proto()))
    }

    async fn get(
        &self,
        request: Request<pb::GetExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        let who = principal_of(&request)?;
        let rec = self.visible(&who, &request.get_ref().experiment_id).await?;
        Ok(Response::new(rec.to_proto()))
    }

    async fn list(
        &self,
        request: Request<pb::ListExperimentsRequest>,
    ) -> Result<Response<pb::ListExperimentsResponse>, Status> {
        let who = principal_of(&request)?;
        let q = self.queue()?.clone();
        let r = request.into_inner();
        let owner = if r.owner.is_empty() {
            (!self.is_admin(&who)).then(|| who.to_string())
        } else if r.owner == who.as_str() || self.is_admin(&who) {
            Some(r.owner.clone())
        } else {
            return Err(Status::permission_denied(
                "owner: only admins may list another principal's experiments",
            ));
        };
        let state = match pb::ExperimentState::try_from(r.state) {
            Ok(s) => State::from_proto(s),
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "state: unknown value {}",
                    r.state
                )))
            }
        };
        let limit = match r.page_size {
            0 => 50,
            n if n <= 500 => n,
            n => {
                return Err(Status::invalid_argument(format!(
                    "page_size: at most 500, got {n}"
                )))
            }
        };
        let before_seq = if r.page_token.is_empty() {
            None
        } else {
            Some(r.page_token.parse::<i64>().map_err(|_| {
                Status::invalid_argument("page_token: not a token from a previous response")
            })?)
        };
        let filter = ListFilter {
            state,
            target: (!r.target.is_empty()).then(|| r.target.clone()),
            owner,
            before_seq,
            limit: limit + 1,
        };
        let store = q.store.clone();
        let rows = blocking(move || store.list(&filter)).await?;
        Ok(Response::new(list_page(&rows, limit as usize)))
    }

    async fn cancel(
        &self,
        request: Request<pb::CancelExperimentRequest>,
    ) -> Result<Response<pb::Experiment>, Status> {
        let who = principal_of(&request)?;
        let id = request.get_ref().experiment_id.clone();
        let rec = self.visible(&who, &id).await?;
        if rec.state.is_final() {
            return Err(Status::failed_precondition(format!(
                "experiment_id: '{id}' is already {}",
                rec.state.as_str()
            )));
        }
        let q = self.queue()?.clone();
        let store = q.store.clone();
        let key = id.clone();
        let rec = blocking(move || store.cancel(&key))
            .await?
            .ok_or_else(|| Status::not_found(format!("experiment_id: no experiment '{id}'")))?;
        tracing::info!(%id, by = %who, "experiment cancel requested");
        let _ = q.changes.send(id);
        Ok(Response::new(rec.to_proto()))
    }

    type WatchStream = WatchStream;

    async fn watch(
        &self,
        request: Request<pb::WatchExperimentRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let who = principal_of(&request)?;
        let id = request.get_ref().experiment_id.clone();
        let q = self.queue()?.clone();
        // Subscribe before the first read, so no change falls between the two.
        let mut changes = q.changes.subscribe();
        let first = self.visible(&who, &id).await?;
        // Given back when the stream's task ends (its end, or the client gone: within a poll).
        let held = self.watches.take(&who)?;
        let stream = async_stream(move |tx| async move {
            let _held = held;
            let mut last = first.to_proto();
            let mut done = first.state.is_final();
            if tx.send(Ok(last.clone())).await.is_err() {
                return;
            }
            // Changes made here are announced; those of another replica (PostgreSQL) are seen by
            // reading again once a second, on a timer of its own: announcements of other
            // experiments (many a second on a busy server) must not keep putting it off.
            let mut reread =
                tokio::time::interval_at(tokio::time::Instant::now() + WATCH_POLL, WATCH_POLL);
            reread.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            while !done && !tx.is_closed() {
                tokio::select! {
                    changed = changes.recv() => match changed {
                        Ok(changed) if changed != id => continue,
                        Ok(_) | Err(tokio::sync::broadcast::error::RecvError::Lagged(_)) => {}
                        Err(tokio::sync::broadcast::error::RecvError::Closed) => return,
                    },
                    _ = reread.tick() => {}
                }
                let store = q.store.clone();
                let key = id.clone();
                let now = match blocking(move || store.get(&key)).await {
                    Ok(Some(r)) => r,
                    Ok(None) => return,
                    Err(e) => {
                        let _ = tx.send(Err(e)).await;
                        return;
                    }
                };
                done = now.state.is_final();
                let msg = now.to_proto();
                if msg != last {
                    last = msg.clone();
                    if tx.send(Ok(msg)).await.is_err() {
                        return;
                    }
                }
            }
        });
        Ok(Response::new(stream))
    }

    async fn results(
        &self,
        request: Request<pb::ResultsRequest>,
    ) -> Result<Response<pb::ExperimentResults>, Status> {
        let who = principal_of(&request)?;
        let rec = self.visible(&who, &request.get_ref().experiment_id).await?;
        let q = self.queue()?.clone();
        let r = rec.clone();
        let (runs, tables, tuned) = blocking(move || {
            let rows = q.store.runs(&r.id)?;
            if r.spec.tune.is_some() {
                // Validated on submission; a newer server may be stricter.
                let plan = plan::plan(&r.spec).map_err(|e| {
                    StoreError::Corrupt(format!("{}: the spec is no longer valid: {e}", r.id))
                })?;
                let t = experiment::tune_job::results(&r, &plan, &rows)?;
                return Ok((t.runs, t.tables, t.tuned));
            }
            let runs = rows
                .iter()
                .map(|row| experiment::run_result(&r.spec, row))
                .collect::<Result<Vec<_>, _>>()?;
            let tables = experiment::tables(&r.spec, &runs);
            Ok((runs, tables, None))
        })
        .await?;
        Ok(Response::new(pb::ExperimentResults {
            experiment: Some(rec.to_proto()),
            runs,
            tables,
            tuned,
            server_version: env!("CARGO_PKG_VERSION").to_string(),
        }))
    }

    type SeriesStream = SeriesStream;

    async fn series(
        &self,
        request: Request<pb::SeriesRequest>,
    ) -> Result<Response<Self::SeriesStream>, Status> {
        let who = principal_of(&request)?;
        let index = request.get_ref().run_index;
        let rec = self.visible(&who, &request.get_ref().experiment_id).await?;
        let q = self.queue()?.clone();
        let id = rec.id.clone();
        let store = q.store.clone();
        let header = blocking(move || {
            let runs = store.runs(&id)?;
            if !runs.iter().any(|r| r.index == index) {
                return Ok(Err(runs.len()));
            }
            Ok(store.series_header(&id, index)?.ok_or(runs.len()))
        })
        .await?
        .map_err(|stored| {
            Status::not_found(format!(
                "run_index: experiment '{}' has no finished run {index} ({stored} stored)",
                rec.id
            ))
        })?;
        // Each chunk is made on a blocking thread only when the transport asks for it (HTTP/2
        // flow control): a reader that stops reading holds no thread, no open file and at most a
        // chunk, and no call ever holds the whole recording (~80 MB for 200 000 steps).
        let cursor = SeriesCursor {
            store: q.store.clone(),
            id: rec.id,
            index,
            csv: series::CsvChunks::new(header),
        };
        let chunks = futures_util::stream::unfold(Some(cursor), |cursor| async move {
            let mut c = cursor?;
            let made = tokio::task::spawn_blocking(move || {
                let SeriesCursor {
                    store,
                    id,
                    index,
                    csv,
                } = &mut c;
                let chunk = csv.next_chunk(CHUNK_BYTES, |offset, len| {
                    store.series_bytes(id, *index, offset, len)
                });
                (chunk, c)
            })
            .await;
            match made {
                Ok((Ok(Some(data)), c)) => Some((Ok(pb::SeriesChunk { data }), Some(c))),
                Ok((Ok(None), _)) => None,
                Ok((Err(e), _)) => Some((Err(super::errors::store(e)), None)),
                Err(e) => Some((Err(Status::internal(format!("series task: {e}"))), None)),
            }
        });
        Ok(Response::new(Box::pin(chunks)))
    }
}

/// Where a Series stream is: the run, and how far its CSV has been sent.
struct SeriesCursor {
    store: Arc<dyn Store>,
    id: String,
    index: u32,
    csv: series::CsvChunks,
}

/// A stream fed by a task through a small channel (the task ends when the client goes away).
/// Room left in a List answer for its page token and framing.
const LIST_SLACK_BYTES: usize = 1024;

/// A page of at most `limit` rows (`rows` may hold one more, which says there is a next page)
/// that stays under the message size limit: a page of large specs ends early, and its token
/// points at the first one left out. One row is always sent (Submit bounded its spec already).
fn list_page(rows: &[Record], limit: usize) -> pb::ListExperimentsResponse {
    use prost::Message;
    let budget = MAX_MESSAGE_BYTES - LIST_SLACK_BYTES;
    let mut experiments = Vec::with_capacity(rows.len().min(limit));
    let mut bytes = 0;
    for r in rows.iter().take(limit) {
        let e = r.to_proto();
        // The field's tag and length prefix: at most 1 + 10 bytes.
        let size = e.encoded_len() + 11;
        if !experiments.is_empty() && bytes + size > budget {
            break;
        }
        bytes += size;
        experiments.push(e);
    }
    let next_page_token = if experiments.len() < rows.len() {
        rows[experiments.len() - 1].seq.to_string()
    } else {
        String::new()
    };
    pb::ListExperimentsResponse {
        experiments,
        next_page_token,
    }
}

fn async_stream<T, F, Fut>(f: F) -> Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>
where
    T: Send + 'static,
    F: FnOnce(tokio::sync::mpsc::Sender<Result<T, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tokio::spawn(f(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}
