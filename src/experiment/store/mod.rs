//! Where experiments are kept: the queue, each run's metrics and its time series, behind one
//! [`Store`] trait with two implementations — [`sqlite::SqliteStore`] (embedded, one server:
//! WAL, recovery when it opens) and [`postgres::PgStore`] (several `torqued serve` replicas on
//! one queue: `FOR UPDATE SKIP LOCKED` claims and leases that expire when a replica dies).
//!
//! Every method is a short blocking transaction: call them from blocking code (the service and
//! the workers use `spawn_blocking`), never while holding a lock across an await.

pub mod postgres;
pub mod sqlite;

use crate::closed_loop::Recording;
use crate::experiment::series;
use crate::wire::proto::v1 as pb;

pub use self::postgres::PgStore;
pub use sqlite::SqliteStore;

/// A store that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("experiment store: {0}")]
    Sqlite(#[from] rusqlite::Error),
    #[error("experiment store {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("experiment store: {0}")]
    Corrupt(String),
    #[error("experiment store {dir}: in use by another server ({holder}); one server per data_dir (stop that one first, or share one queue between servers with database_url)")]
    Locked { dir: String, holder: String },
    #[error("experiment store: {0}")]
    Series(#[from] series::SeriesError),
    #[error("experiment store (PostgreSQL): {0}")]
    Postgres(#[from] ::postgres::Error),
    #[error("experiment store: the database has schema version {found}, this build knows up to {known}: upgrade torqued")]
    TooNew { found: i64, known: usize },
}

/// Where an experiment is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum State {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl State {
    pub fn as_str(&self) -> &'static str {
        match self {
            State::Queued => "queued",
            State::Running => "running",
            State::Succeeded => "succeeded",
            State::Failed => "failed",
            State::Cancelled => "cancelled",
        }
    }

    fn parse(s: &str) -> Result<Self, StoreError> {
        Ok(match s {
            "queued" => State::Queued,
            "running" => State::Running,
            "succeeded" => State::Succeeded,
            "failed" => State::Failed,
            "cancelled" => State::Cancelled,
            other => return Err(StoreError::Corrupt(format!("unknown state '{other}'"))),
        })
    }

    /// Succeeded, failed or cancelled: nothing changes any more.
    pub fn is_final(&self) -> bool {
        matches!(self, State::Succeeded | State::Failed | State::Cancelled)
    }

    pub fn to_proto(self) -> pb::ExperimentState {
        match self {
            State::Queued => pb::ExperimentState::Queued,
            State::Running => pb::ExperimentState::Running,
            State::Succeeded => pb::ExperimentState::Succeeded,
            State::Failed => pb::ExperimentState::Failed,
            State::Cancelled => pb::ExperimentState::Cancelled,
        }
    }

    pub fn from_proto(s: pb::ExperimentState) -> Option<Self> {
        match s {
            pb::ExperimentState::Unspecified => None,
            pb::ExperimentState::Queued => Some(State::Queued),
            pb::ExperimentState::Running => Some(State::Running),
            pb::ExperimentState::Succeeded => Some(State::Succeeded),
            pb::ExperimentState::Failed => Some(State::Failed),
            pb::ExperimentState::Cancelled => Some(State::Cancelled),
        }
    }
}

/// One experiment as stored.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    pub seq: i64,
    pub id: String,
    pub owner: String,
    pub spec: pb::ExperimentSpec,
    pub state: State,
    pub reason: String,
    pub progress_percent: f64,
    pub runs_done: u32,
    pub runs_total: u32,
    pub cancel_requested: bool,
    pub attempts: u32,
    pub submitted_ms: i64,
    pub started_ms: i64,
    pub finished_ms: i64,
}

impl Record {
    pub fn to_proto(&self) -> pb::Experiment {
        pb::Experiment {
            id: self.id.clone(),
            owner: self.owner.clone(),
            spec: Some(self.spec.clone()),
            state: self.state.to_proto() as i32,
            reason: self.reason.clone(),
            progress_percent: self.progress_percent,
            runs_done: self.runs_done,
            runs_total: self.runs_total,
            submitted_unix_ms: self.submitted_ms,
            started_unix_ms: self.started_ms,
            finished_unix_ms: self.finished_ms,
            attempts: self.attempts,
        }
    }
}

/// One finished run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunRow {
    pub index: u32,
    pub controller: u32,
    pub repetition: u32,
    /// [`crate::figures::Figures`] as JSON.
    pub metrics_json: String,
    pub warnings: Vec<String>,
}

/// What [`Store::list`] returns.
#[derive(Debug, Clone, Default)]
pub struct ListFilter {
    pub state: Option<State>,
    pub target: Option<String>,
    pub owner: Option<String>,
    /// Only experiments submitted before this sequence number (paging, newest first).
    pub before_seq: Option<i64>,
    pub limit: u32,
}

/// What opening the store found left over from a server that stopped mid-run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Recovery {
    /// Simulated experiments that were running: queued again.
    pub requeued: Vec<String>,
    /// Experiments on hardware that were running: failed ("interrupted").
    pub interrupted: Vec<String>,
    /// Running experiments whose cancel had been asked for: cancelled.
    pub cancelled: Vec<String>,
}

/// The reason an interrupted hardware run failed with.
pub const INTERRUPTED: &str = "interrupted: the server stopped during the run (runs on hardware are never retried automatically)";

/// The queue and the results, whatever keeps them.
pub trait Store: Send + Sync {
    /// Stores a new experiment, queued.
    fn submit(
        &self,
        owner: &str,
        spec: &pb::ExperimentSpec,
        runs_total: u32,
    ) -> Result<Record, StoreError>;
    fn get(&self, id: &str) -> Result<Option<Record>, StoreError>;
    /// Newest first.
    fn list(&self, f: &ListFilter) -> Result<Vec<Record>, StoreError>;
    /// Takes the next runnable experiment for `target` (highest priority, then the oldest;
    /// earliest start reached) and marks it running, for this server. `now_ms` is the caller's
    /// clock: SQLite (one server) compares with it; PostgreSQL ignores it and compares on the
    /// database's clock, which every replica shares.
    fn claim(&self, target: &str, now_ms: i64) -> Result<Option<Record>, StoreError>;
    /// The earliest start among queued experiments of `target`.
    fn next_start_ms(&self, target: &str) -> Result<Option<i64>, StoreError>;
    /// Records progress (and renews this server's lease); `false` when the experiment is no
    /// longer this server's to run (its lease expired and another replica took it over).
    fn set_progress(&self, id: &str, percent: f64) -> Result<bool, StoreError>;
    /// Records a finished run, its series and the experiment's progress, atomically.
    fn add_run(
        &self,
        id: &str,
        run: &RunRow,
        series: &Recording,
        percent: f64,
    ) -> Result<(), StoreError>;
    fn runs(&self, id: &str) -> Result<Vec<RunRow>, StoreError>;
    /// The shape of one finished run's time series, without its samples (`None`: no such run).
    /// A reader then takes the rows a chunk at a time with [`Store::series_bytes`], so no call
    /// holds a whole recording.
    fn series_header(&self, id: &str, index: u32) -> Result<Option<series::Header>, StoreError>;
    /// `len` bytes of that series' layout ([`crate::experiment::series`]) from `offset` on.
    fn series_bytes(
        &self,
        id: &str,
        index: u32,
        offset: u64,
        len: usize,
    ) -> Result<Vec<u8>, StoreError>;
    /// Ends a running experiment (if it is still this server's).
    fn finish(&self, id: &str, state: State, reason: &str) -> Result<(), StoreError>;
    /// Cancels: a queued experiment at once; a running one is flagged (its runner stops at the
    /// next progress point). `None` if there is no such experiment.
    fn cancel(&self, id: &str) -> Result<Option<Record>, StoreError>;

    // ---- Shared experiments (tuning jobs): every worker of every replica scores candidates.

    /// Running tuning jobs of `target` (priority, then submission order): any worker may help.
    fn shared_running(&self, target: &str) -> Result<Vec<Record>, StoreError>;
    /// Takes candidate `index` of the running experiment `id` for `worker`, atomically: only if
    /// it is not stored yet and not claimed by another worker whose claim is still live (a
    /// claim lasts [`CANDIDATE_LEASE`] on SQLite, the store's lease on PostgreSQL, renewed by
    /// [`Store::renew_candidate`]). An expired claim taken over is counted (`takeovers`).
    fn claim_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError>;
    /// Renews `worker`'s claim on a candidate (and, PostgreSQL, the experiment's lease);
    /// `false` when the claim is no longer its own or the experiment no longer runs.
    fn renew_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError>;
    /// Stores a scored candidate (no series) and the experiment's progress (runs stored of
    /// `runs_total`), atomically, if the experiment still runs and the candidate is not stored
    /// yet; `true` when this call stored it.
    fn add_candidate(&self, id: &str, run: &RunRow) -> Result<bool, StoreError>;
    /// Ends a running shared experiment, whoever claimed it; `true` if this call ended it.
    fn finish_shared(&self, id: &str, state: State, reason: &str) -> Result<bool, StoreError>;
    /// Who holds (or held, for a stored candidate) each candidate's claim:
    /// `(index, holder, takeovers)`, by index.
    fn candidate_claims(&self, id: &str) -> Result<Vec<(u32, String, u32)>, StoreError>;
}

/// How long a candidate claim lasts on SQLite without renewal (one server: it only matters if a
/// worker dies without the server; the claims of a dead server are dropped when it reopens).
pub const CANDIDATE_LEASE: std::time::Duration = std::time::Duration::from_secs(10);

fn new_id() -> Result<String, StoreError> {
    let mut b = [0u8; 8];
    getrandom::fill(&mut b).map_err(|e| StoreError::Corrupt(format!("no randomness: {e}")))?;
    Ok(format!(
        "exp-{}",
        b.iter().map(|x| format!("{x:02x}")).collect::<String>()
    ))
}

/// Milliseconds since the Unix epoch.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}
