//! The embedded store: the experiment queue and its results in SQLite (WAL, `synchronous = FULL`): an experiment the
//! server has answered for is on disk, and survives a SIGKILL. Time series live in one file per
//! run under `DATA_DIR/series/`, named from the database.
//!
//! One connection behind a mutex: every call is a short transaction, made from blocking code
//! (the service calls it through `spawn_blocking`), never held across an await.
//!
//! On open, experiments left `running` by a server that died are recovered: simulated ones go
//! back to the queue (their finished runs are kept and not run again), any other is marked
//! failed ("interrupted") — a run on hardware is never retried automatically.
//!
//! Recovery assumes the server that left them is gone, so one store per directory: the store
//! holds an exclusive advisory lock (`flock`) on `DATA_DIR/torqued.lock` for as long as it is
//! open (the kernel drops it when the process dies, however it dies), and a second open — another
//! `torqued serve` on the same `data_dir` — is refused before it touches anything.

use std::io::{Read, Seek, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use prost::Message as _;
use rusqlite::{params, Connection, OptionalExtension};

use crate::closed_loop::Recording;
use crate::experiment::series;
use crate::wire::proto::v1 as pb;

use super::{
    new_id, now_ms, ListFilter, Record, Recovery, RunRow, State, Store, StoreError, INTERRUPTED,
};

/// The schema, one script per version; `PRAGMA user_version` says how many were applied.
const MIGRATIONS: &[&str] = &[
    // 1: the queue and the runs.
    "CREATE TABLE experiments (
        seq INTEGER PRIMARY KEY AUTOINCREMENT,
        id TEXT NOT NULL UNIQUE,
        owner TEXT NOT NULL,
        name TEXT NOT NULL,
        target TEXT NOT NULL,
        priority INTEGER NOT NULL,
        not_before_ms INTEGER NOT NULL,
        spec BLOB NOT NULL,
        state TEXT NOT NULL CHECK (state IN ('queued','running','succeeded','failed','cancelled')),
        reason TEXT NOT NULL DEFAULT '',
        runs_total INTEGER NOT NULL,
        runs_done INTEGER NOT NULL DEFAULT 0,
        progress REAL NOT NULL DEFAULT 0,
        cancel_requested INTEGER NOT NULL DEFAULT 0,
        attempts INTEGER NOT NULL DEFAULT 0,
        submitted_ms INTEGER NOT NULL,
        started_ms INTEGER NOT NULL DEFAULT 0,
        finished_ms INTEGER NOT NULL DEFAULT 0
    );
    CREATE INDEX experiments_queue ON experiments (state, priority DESC, seq);
    CREATE TABLE runs (
        experiment_id TEXT NOT NULL REFERENCES experiments (id),
        idx INTEGER NOT NULL,
        controller INTEGER NOT NULL,
        repetition INTEGER NOT NULL,
        metrics TEXT NOT NULL,
        warnings TEXT NOT NULL,
        series_file TEXT NOT NULL,
        PRIMARY KEY (experiment_id, idx)
    );",
    // 2: tuning jobs, shared by the workers: who scores which candidate (a row stays once its
    // candidate is stored, naming who scored it; series_file '' for a candidate: none stored).
    "ALTER TABLE experiments ADD COLUMN shared INTEGER NOT NULL DEFAULT 0;
    CREATE TABLE candidate_claims (
        experiment_id TEXT NOT NULL REFERENCES experiments (id),
        idx INTEGER NOT NULL,
        holder TEXT NOT NULL,
        expires_ms INTEGER NOT NULL,
        takeovers INTEGER NOT NULL DEFAULT 0,
        PRIMARY KEY (experiment_id, idx)
    );",
];

/// The lock file of a data directory (see the module's comment).
pub const LOCK_FILE: &str = "torqued.lock";

/// The SQLite store (one server).
pub struct SqliteStore {
    conn: Mutex<Connection>,
    dir: PathBuf,
    /// Holds the directory's lock; declared last, so it is released after the connection closes.
    _lock: std::fs::File,
}

/// Takes the directory's lock, or says who holds it.
fn lock(dir: &Path) -> Result<std::fs::File, StoreError> {
    let path = dir.join(LOCK_FILE);
    let io = |source| StoreError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    // SAFETY: flock takes a descriptor that `f` owns and flags; no memory is passed.
    if unsafe { libc::flock(f.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
        let e = std::io::Error::last_os_error();
        if e.raw_os_error() != Some(libc::EWOULDBLOCK) {
            return Err(io(e));
        }
        let mut holder = String::new();
        let _ = f.read_to_string(&mut holder);
        let holder = holder.trim();
        return Err(StoreError::Locked {
            dir: dir.display().to_string(),
            holder: if holder.is_empty() {
                "a process that has not written its pid yet".into()
            } else {
                holder.to_string()
            },
        });
    }
    // Ours: say who holds it, for the next one refused.
    f.set_len(0).map_err(io)?;
    f.rewind().map_err(io)?;
    writeln!(f, "torqued serve, pid {}", std::process::id()).map_err(io)?;
    Ok(f)
}

const COLUMNS: &str = "seq, id, owner, spec, state, reason, progress, runs_done, runs_total, \
                       cancel_requested, attempts, submitted_ms, started_ms, finished_ms";

fn record(row: &rusqlite::Row<'_>) -> rusqlite::Result<(Record, Vec<u8>, String)> {
    let spec: Vec<u8> = row.get(3)?;
    let state: String = row.get(4)?;
    Ok((
        Record {
            seq: row.get(0)?,
            id: row.get(1)?,
            owner: row.get(2)?,
            spec: pb::ExperimentSpec::default(),
            state: State::Queued,
            reason: row.get(5)?,
            progress_percent: row.get(6)?,
            runs_done: row.get(7)?,
            runs_total: row.get(8)?,
            cancel_requested: row.get::<_, i64>(9)? != 0,
            attempts: row.get(10)?,
            submitted_ms: row.get(11)?,
            started_ms: row.get(12)?,
            finished_ms: row.get(13)?,
        },
        spec,
        state,
    ))
}

fn decode((mut r, spec, state): (Record, Vec<u8>, String)) -> Result<Record, StoreError> {
    r.spec = pb::ExperimentSpec::decode(spec.as_slice())
        .map_err(|e| StoreError::Corrupt(format!("experiment {}: spec: {e}", r.id)))?;
    r.state = State::parse(&state)?;
    Ok(r)
}

impl SqliteStore {
    /// Opens (creating) the store in `dir`, migrates it, and recovers what a dead server left.
    pub fn open(dir: &Path) -> Result<(Self, Recovery), StoreError> {
        let io = |source| StoreError::Io {
            path: dir.display().to_string(),
            source,
        };
        std::fs::create_dir_all(dir.join("series")).map_err(io)?;
        let lock = lock(dir)?;
        // The series directory's own entry, before any file in it is relied on.
        series::sync_dir(dir)?;
        let mut conn = Connection::open(dir.join("experiments.sqlite3"))?;
        conn.busy_timeout(std::time::Duration::from_secs(5))?;
        let mode: String = conn.query_row("PRAGMA journal_mode = WAL", [], |r| r.get(0))?;
        if !mode.eq_ignore_ascii_case("wal") {
            return Err(StoreError::Corrupt(format!(
                "journal mode '{mode}' instead of WAL"
            )));
        }
        conn.execute_batch("PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;")?;
        migrate(&mut conn)?;
        let store = Self {
            conn: Mutex::new(conn),
            dir: dir.to_path_buf(),
            _lock: lock,
        };
        let recovery = store.recover()?;
        Ok((store, recovery))
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave a transaction half-applied (SQLite rolls it
        // back), so a poisoned lock is still a usable connection.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The directory of the store.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn recover(&self) -> Result<Recovery, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let ids = |tx: &rusqlite::Transaction<'_>, sql: &str| -> Result<Vec<String>, StoreError> {
            let mut st = tx.prepare(sql)?;
            let rows = st.query_map([], |r| r.get::<_, String>(0))?;
            Ok(rows.collect::<Result<_, _>>()?)
        };
        let cancelled = ids(
            &tx,
            "SELECT id FROM experiments WHERE state = 'running' AND cancel_requested = 1 ORDER BY seq",
        )?;
        let requeued = ids(
            &tx,
            "SELECT id FROM experiments WHERE state = 'running' AND cancel_requested = 0 AND target = 'sim' ORDER BY seq",
        )?;
        let interrupted = ids(
            &tx,
            "SELECT id FROM experiments WHERE state = 'running' AND cancel_requested = 0 AND target != 'sim' ORDER BY seq",
        )?;
        let now = now_ms();
        tx.execute(
            "UPDATE experiments SET state = 'cancelled', reason = 'cancelled by its owner', finished_ms = ?1
             WHERE state = 'running' AND cancel_requested = 1",
            [now],
        )?;
        tx.execute(
            "UPDATE experiments SET state = 'queued' WHERE state = 'running' AND target = 'sim'",
            [],
        )?;
        tx.execute(
            "UPDATE experiments SET state = 'failed', reason = ?1, finished_ms = ?2 WHERE state = 'running'",
            params![INTERRUPTED, now],
        )?;
        // The dead server's candidates in flight: free again (those stored keep their row).
        tx.execute(
            "DELETE FROM candidate_claims WHERE NOT EXISTS (SELECT 1 FROM runs r
               WHERE r.experiment_id = candidate_claims.experiment_id AND r.idx = candidate_claims.idx)",
            [],
        )?;
        tx.commit()?;
        Ok(Recovery {
            requeued,
            interrupted,
            cancelled,
        })
    }

    /// Where a run's series file is (or goes).
    pub fn series_path(&self, file: &str) -> PathBuf {
        self.dir.join("series").join(file)
    }

    fn series_file(id: &str, index: u32) -> String {
        format!("{id}-{index}.tqs")
    }

    /// The series file of a finished run, from its row.
    fn series_file_of(&self, id: &str, index: u32) -> Result<Option<PathBuf>, StoreError> {
        let file: Option<String> = self
            .conn()
            .query_row(
                "SELECT series_file FROM runs WHERE experiment_id = ?1 AND idx = ?2 AND series_file != ''",
                params![id, index],
                |r| r.get(0),
            )
            .optional()?;
        Ok(file.map(|f| self.series_path(&f)))
    }
}

impl Store for SqliteStore {
    fn submit(
        &self,
        owner: &str,
        spec: &pb::ExperimentSpec,
        runs_total: u32,
    ) -> Result<Record, StoreError> {
        let id = new_id()?;
        let conn = self.conn();
        conn.execute(
            "INSERT INTO experiments (id, owner, name, target, priority, not_before_ms, spec, state, runs_total, submitted_ms, shared)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, 'queued', ?8, ?9, ?10)",
            params![
                id,
                owner,
                spec.name,
                spec.target,
                spec.priority,
                spec.not_before_unix_ms,
                spec.encode_to_vec(),
                runs_total,
                now_ms(),
                spec.tune.is_some()
            ],
        )?;
        // Read back under the same lock: released first, a worker could claim it in between and
        // the caller would be told "running" for what it just queued.
        let row = conn
            .query_row(
                &format!("SELECT {COLUMNS} FROM experiments WHERE id = ?1"),
                [&id],
                record,
            )
            .optional()?;
        drop(conn);
        row.map(decode)
            .transpose()?
            .ok_or_else(|| StoreError::Corrupt(format!("{id} vanished after insert")))
    }

    fn get(&self, id: &str) -> Result<Option<Record>, StoreError> {
        let conn = self.conn();
        let row = conn
            .query_row(
                &format!("SELECT {COLUMNS} FROM experiments WHERE id = ?1"),
                [id],
                record,
            )
            .optional()?;
        row.map(decode).transpose()
    }

    /// Newest first.
    fn list(&self, f: &ListFilter) -> Result<Vec<Record>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare(&format!(
            "SELECT {COLUMNS} FROM experiments
             WHERE (?1 IS NULL OR state = ?1) AND (?2 IS NULL OR target = ?2)
               AND (?3 IS NULL OR owner = ?3) AND (?4 IS NULL OR seq < ?4)
             ORDER BY seq DESC LIMIT ?5"
        ))?;
        let rows = st.query_map(
            params![
                f.state.map(|s| s.as_str()),
                f.target,
                f.owner,
                f.before_seq,
                f.limit
            ],
            record,
        )?;
        rows.map(|r| decode(r?)).collect()
    }

    /// Takes the next runnable experiment for `target` (highest priority, then the oldest;
    /// earliest start reached) and marks it running.
    fn claim(&self, target: &str, now_ms: i64) -> Result<Option<Record>, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
        let id: Option<String> = tx
            .query_row(
                "SELECT id FROM experiments WHERE state = 'queued' AND target = ?1 AND not_before_ms <= ?2
                 ORDER BY priority DESC, seq LIMIT 1",
                params![target, now_ms],
                |r| r.get(0),
            )
            .optional()?;
        let Some(id) = id else {
            return Ok(None);
        };
        tx.execute(
            "UPDATE experiments SET state = 'running', attempts = attempts + 1, started_ms = ?2 WHERE id = ?1",
            params![id, now_ms],
        )?;
        tx.commit()?;
        drop(conn);
        self.get(&id)
    }

    /// The earliest start among queued experiments of `target` that are waiting for it.
    fn next_start_ms(&self, target: &str) -> Result<Option<i64>, StoreError> {
        let conn = self.conn();
        Ok(conn.query_row(
            "SELECT MIN(not_before_ms) FROM experiments WHERE state = 'queued' AND target = ?1",
            [target],
            |r| r.get(0),
        )?)
    }

    fn set_progress(&self, id: &str, percent: f64) -> Result<bool, StoreError> {
        // One server owns every running experiment of its own store.
        self.conn().execute(
            "UPDATE experiments SET progress = ?2 WHERE id = ?1 AND state = 'running'",
            params![id, percent],
        )?;
        Ok(true)
    }

    /// The series file first (synced, renamed into place), then the row that names it.
    fn add_run(
        &self,
        id: &str,
        run: &RunRow,
        series: &Recording,
        percent: f64,
    ) -> Result<(), StoreError> {
        let file = Self::series_file(id, run.index);
        series::write(&self.series_path(&file), series)?;
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        let warnings =
            serde_json::to_string(&run.warnings).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        tx.execute(
            "INSERT OR REPLACE INTO runs (experiment_id, idx, controller, repetition, metrics, warnings, series_file)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                id,
                run.index,
                run.controller,
                run.repetition,
                run.metrics_json,
                warnings,
                file
            ],
        )?;
        tx.execute(
            "UPDATE experiments SET runs_done = (SELECT COUNT(*) FROM runs WHERE experiment_id = ?1), progress = ?2
             WHERE id = ?1",
            params![id, percent],
        )?;
        tx.commit()?;
        Ok(())
    }

    fn runs(&self, id: &str) -> Result<Vec<RunRow>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare(
            "SELECT idx, controller, repetition, metrics, warnings FROM runs
             WHERE experiment_id = ?1 ORDER BY idx",
        )?;
        let rows = st.query_map([id], |r| {
            Ok((
                r.get::<_, u32>(0)?,
                r.get::<_, u32>(1)?,
                r.get::<_, u32>(2)?,
                r.get::<_, String>(3)?,
                r.get::<_, String>(4)?,
            ))
        })?;
        rows.map(|r| {
            let (index, controller, repetition, metrics_json, warnings) = r?;
            let warnings = serde_json::from_str(&warnings)
                .map_err(|e| StoreError::Corrupt(format!("{id} run {index}: warnings: {e}")))?;
            Ok(RunRow {
                index,
                controller,
                repetition,
                metrics_json,
                warnings,
            })
        })
        .collect()
    }

    fn series_header(&self, id: &str, index: u32) -> Result<Option<series::Header>, StoreError> {
        self.series_file_of(id, index)?
            .map(|path| Ok(series::read_header(&path)?))
            .transpose()
    }

    fn series_bytes(
        &self,
        id: &str,
        index: u32,
        offset: u64,
        len: usize,
    ) -> Result<Vec<u8>, StoreError> {
        let path = self.series_file_of(id, index)?.ok_or_else(|| {
            StoreError::Corrupt(format!("{id} run {index}: no series (the run is gone)"))
        })?;
        Ok(series::read_bytes(&path, offset, len)?)
    }

    /// Ends a running experiment.
    fn finish(&self, id: &str, state: State, reason: &str) -> Result<(), StoreError> {
        let progress = if state == State::Succeeded {
            "100.0"
        } else {
            "progress"
        };
        self.conn().execute(
            &format!(
                "UPDATE experiments SET state = ?2, reason = ?3, finished_ms = ?4, progress = {progress}
                 WHERE id = ?1 AND state = 'running'"
            ),
            params![id, state.as_str(), reason, now_ms()],
        )?;
        Ok(())
    }

    /// Cancels: a queued experiment at once; a running one is flagged (its runner stops at the
    /// next progress point and calls [`Store::finish`]). `None` if there is no such experiment.
    fn cancel(&self, id: &str) -> Result<Option<Record>, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
        tx.execute(
            "UPDATE experiments SET state = 'cancelled', reason = 'cancelled by its owner', finished_ms = ?2
             WHERE id = ?1 AND state = 'queued'",
            params![id, now_ms()],
        )?;
        tx.execute(
            "UPDATE experiments SET cancel_requested = 1 WHERE id = ?1 AND state = 'running'",
            [id],
        )?;
        tx.commit()?;
        drop(conn);
        self.get(id)
    }

    fn shared_running(&self, target: &str) -> Result<Vec<Record>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare(&format!(
            "SELECT {COLUMNS} FROM experiments WHERE state = 'running' AND shared = 1 AND target = ?1
             ORDER BY priority DESC, seq"
        ))?;
        let rows = st.query_map([target], record)?;
        rows.map(|r| decode(r?)).collect()
    }

    fn claim_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError> {
        let now = now_ms();
        let n = self.conn().execute(
            "INSERT INTO candidate_claims (experiment_id, idx, holder, expires_ms)
             SELECT ?1, ?2, ?3, ?4 + ?5
             WHERE EXISTS (SELECT 1 FROM experiments WHERE id = ?1 AND state = 'running')
               AND NOT EXISTS (SELECT 1 FROM runs WHERE experiment_id = ?1 AND idx = ?2)
             ON CONFLICT (experiment_id, idx) DO UPDATE
               SET holder = excluded.holder, expires_ms = excluded.expires_ms,
                   takeovers = candidate_claims.takeovers + 1
               WHERE candidate_claims.expires_ms < ?4",
            params![
                id,
                index,
                worker,
                now,
                super::CANDIDATE_LEASE.as_millis() as i64
            ],
        )?;
        Ok(n == 1)
    }

    fn renew_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError> {
        let n = self.conn().execute(
            "UPDATE candidate_claims SET expires_ms = ?4 + ?5
             WHERE experiment_id = ?1 AND idx = ?2 AND holder = ?3
               AND EXISTS (SELECT 1 FROM experiments WHERE id = ?1 AND state = 'running')",
            params![
                id,
                index,
                worker,
                now_ms(),
                super::CANDIDATE_LEASE.as_millis() as i64
            ],
        )?;
        Ok(n == 1)
    }

    fn add_candidate(&self, id: &str, run: &RunRow) -> Result<bool, StoreError> {
        let warnings =
            serde_json::to_string(&run.warnings).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let mut conn = self.conn();
        let tx = conn.transaction_with_behavior(rusqlite::TransactionBehavior::Immediate)?;
        let stored = tx.execute(
            "INSERT OR IGNORE INTO runs (experiment_id, idx, controller, repetition, metrics, warnings, series_file)
             SELECT ?1, ?2, ?3, ?4, ?5, ?6, ''
             WHERE EXISTS (SELECT 1 FROM experiments WHERE id = ?1 AND state = 'running')",
            params![
                id,
                run.index,
                run.controller,
                run.repetition,
                run.metrics_json,
                warnings
            ],
        )?;
        if stored == 1 {
            tx.execute(
                "UPDATE experiments SET runs_done = (SELECT COUNT(*) FROM runs WHERE experiment_id = ?1)
                 WHERE id = ?1",
                [id],
            )?;
            tx.execute(
                "UPDATE experiments SET progress = 100.0 * runs_done / MAX(runs_total, 1) WHERE id = ?1",
                [id],
            )?;
        }
        tx.commit()?;
        Ok(stored == 1)
    }

    fn finish_shared(&self, id: &str, state: State, reason: &str) -> Result<bool, StoreError> {
        let progress = if state == State::Succeeded {
            "100.0"
        } else {
            "progress"
        };
        let n = self.conn().execute(
            &format!(
                "UPDATE experiments SET state = ?2, reason = ?3, finished_ms = ?4, progress = {progress}
                 WHERE id = ?1 AND state = 'running'"
            ),
            params![id, state.as_str(), reason, now_ms()],
        )?;
        Ok(n == 1)
    }

    fn candidate_claims(&self, id: &str) -> Result<Vec<(u32, String, u32)>, StoreError> {
        let conn = self.conn();
        let mut st = conn.prepare(
            "SELECT idx, holder, takeovers FROM candidate_claims WHERE experiment_id = ?1 ORDER BY idx",
        )?;
        let rows = st.query_map([id], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?;
        Ok(rows.collect::<Result<_, _>>()?)
    }
}

fn migrate(conn: &mut Connection) -> Result<(), StoreError> {
    let version: i64 = conn.query_row("PRAGMA user_version", [], |r| r.get(0))?;
    if version > MIGRATIONS.len() as i64 {
        return Err(StoreError::TooNew {
            found: version,
            known: MIGRATIONS.len(),
        });
    }
    for (k, script) in MIGRATIONS.iter().enumerate().skip(version as usize) {
        let tx = conn.transaction()?;
        tx.execute_batch(script)?;
        tx.execute_batch(&format!("PRAGMA user_version = {}", k + 1))?;
        tx.commit()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("torqued-store-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn spec(name: &str, priority: i32, target: &str) -> pb::ExperimentSpec {
        pb::ExperimentSpec {
            name: name.into(),
            target: target.into(),
            priority,
            ..Default::default()
        }
    }

    #[test]
    fn priority_first_then_submission_order_and_the_earliest_start_is_kept() {
        let dir = tmp("order");
        let (s, _) = SqliteStore::open(&dir).unwrap();
        let a = s.submit("alice", &spec("a", 0, "sim"), 1).unwrap();
        let b = s.submit("alice", &spec("b", 5, "sim"), 1).unwrap();
        let c = s.submit("bob", &spec("c", 5, "sim"), 1).unwrap();
        let mut later = spec("d", 9, "sim");
        later.not_before_unix_ms = now_ms() + 3_600_000;
        s.submit("bob", &later, 1).unwrap();
        let order: Vec<String> = (0..3)
            .map(|_| s.claim("sim", now_ms()).unwrap().unwrap().id)
            .collect();
        assert_eq!(order, [b.id, c.id, a.id]);
        assert!(s.claim("sim", now_ms()).unwrap().is_none(), "d waits");
        assert_eq!(
            s.next_start_ms("sim").unwrap(),
            Some(later.not_before_unix_ms)
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn reopening_recovers_what_was_running() {
        let dir = tmp("recover");
        let (s, _) = SqliteStore::open(&dir).unwrap();
        let sim = s.submit("alice", &spec("sim run", 0, "sim"), 2).unwrap();
        let arm = s.submit("alice", &spec("arm run", 0, "arm-1"), 1).unwrap();
        let gone = s.submit("alice", &spec("cancelled", 0, "sim"), 1).unwrap();
        let waiting = s.submit("alice", &spec("waiting", -1, "sim"), 1).unwrap();
        assert_eq!(s.claim("sim", now_ms()).unwrap().unwrap().id, sim.id);
        assert_eq!(s.claim("arm-1", now_ms()).unwrap().unwrap().id, arm.id);
        assert_eq!(s.claim("sim", now_ms()).unwrap().unwrap().id, gone.id);
        s.cancel(&gone.id).unwrap();
        let run = RunRow {
            index: 0,
            controller: 0,
            repetition: 0,
            metrics_json: "{}".into(),
            warnings: vec!["w".into()],
        };
        s.add_run(&sim.id, &run, &Recording::default(), 50.0)
            .unwrap();
        drop(s);
        let (s, rec) = SqliteStore::open(&dir).unwrap();
        assert_eq!(rec.requeued, std::slice::from_ref(&sim.id));
        assert_eq!(rec.interrupted, std::slice::from_ref(&arm.id));
        assert_eq!(rec.cancelled, std::slice::from_ref(&gone.id));
        let again = s.get(&sim.id).unwrap().unwrap();
        assert_eq!((again.state, again.runs_done), (State::Queued, 1));
        assert_eq!(s.runs(&sim.id).unwrap(), [run]);
        let failed = s.get(&arm.id).unwrap().unwrap();
        assert_eq!(
            (failed.state, failed.reason.as_str()),
            (State::Failed, INTERRUPTED)
        );
        assert_eq!(s.get(&waiting.id).unwrap().unwrap().state, State::Queued);
        // The re-queued one runs again, and counts the attempt.
        let next = s.claim("sim", now_ms()).unwrap().unwrap();
        assert_eq!((next.id, next.attempts), (sim.id, 2));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_second_store_on_the_same_directory_is_refused_and_recovers_nothing() {
        let dir = tmp("locked");
        let (first, _) = SqliteStore::open(&dir).unwrap();
        let arm = first
            .submit("alice", &spec("arm run", 0, "arm-1"), 1)
            .unwrap();
        assert_eq!(first.claim("arm-1", now_ms()).unwrap().unwrap().id, arm.id);
        // A second server on the same data_dir would "recover" the first one's hardware run.
        let err = match SqliteStore::open(&dir) {
            Ok((_, recovery)) => panic!("a second store opened, and recovered {recovery:?}"),
            Err(e) => e.to_string(),
        };
        assert!(err.contains(&dir.display().to_string()), "{err}");
        assert!(
            err.contains(&format!("pid {}", std::process::id())),
            "names the holder: {err}"
        );
        let still = first.get(&arm.id).unwrap().unwrap();
        assert_eq!((still.state, still.reason.as_str()), (State::Running, ""));
        // Once the first is gone, the directory opens again (and recovers what it left).
        drop(first);
        let (_, recovery) = SqliteStore::open(&dir).unwrap();
        assert_eq!(recovery.interrupted, [arm.id]);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_candidate_is_claimed_once_stored_once_and_freed_when_the_store_reopens() {
        let dir = tmp("candidates");
        let (s, _) = SqliteStore::open(&dir).unwrap();
        let mut tuning = spec("tune", 0, "sim");
        tuning.tune = Some(pb::TuneSpec::default());
        let job = s.submit("alice", &tuning, 22).unwrap();
        let plain = s.submit("alice", &spec("plain", 0, "sim"), 1).unwrap();
        // Only a running experiment's candidates can be claimed.
        assert!(!s.claim_candidate(&job.id, 0, "w0").unwrap());
        assert!(s.shared_running("sim").unwrap().is_empty());
        assert_eq!(s.claim("sim", now_ms()).unwrap().unwrap().id, job.id);
        assert_eq!(s.claim("sim", now_ms()).unwrap().unwrap().id, plain.id);
        let shared: Vec<String> = s
            .shared_running("sim")
            .unwrap()
            .into_iter()
            .map(|r| r.id)
            .collect();
        assert_eq!(
            shared,
            std::slice::from_ref(&job.id),
            "only the tuning job is shared"
        );
        assert!(s.claim_candidate(&job.id, 0, "w0").unwrap());
        assert!(
            !s.claim_candidate(&job.id, 0, "w1").unwrap(),
            "claimed once"
        );
        assert!(s.claim_candidate(&job.id, 1, "w1").unwrap());
        assert!(s.renew_candidate(&job.id, 0, "w0").unwrap());
        assert!(!s.renew_candidate(&job.id, 0, "w1").unwrap(), "not w1's");
        let row = |index| RunRow {
            index,
            controller: 0,
            repetition: 0,
            metrics_json: "{}".into(),
            warnings: vec![],
        };
        assert!(s.add_candidate(&job.id, &row(0)).unwrap());
        assert!(!s.add_candidate(&job.id, &row(0)).unwrap(), "stored once");
        let rec = s.get(&job.id).unwrap().unwrap();
        assert_eq!(rec.runs_done, 1);
        assert!((rec.progress_percent - 100.0 / 22.0).abs() < 1e-9);
        assert!(s.series_header(&job.id, 0).unwrap().is_none(), "no series");
        // Dead server: candidate 1 was in flight; the stored one keeps its claim.
        drop(s);
        let (s, rec) = SqliteStore::open(&dir).unwrap();
        assert_eq!(rec.requeued, [job.id.clone(), plain.id.clone()]);
        let claims = s.candidate_claims(&job.id).unwrap();
        assert_eq!(claims, [(0, "w0".to_string(), 0)]);
        assert_eq!(s.claim("sim", now_ms()).unwrap().unwrap().id, job.id);
        assert!(
            !s.claim_candidate(&job.id, 0, "w1").unwrap(),
            "stored: never again"
        );
        assert!(s.claim_candidate(&job.id, 1, "w1").unwrap(), "freed");
        assert!(s.finish_shared(&job.id, State::Succeeded, "").unwrap());
        assert!(
            !s.finish_shared(&job.id, State::Failed, "late").unwrap(),
            "ended once"
        );
        assert!(
            !s.add_candidate(&job.id, &row(1)).unwrap(),
            "ended: nothing stored"
        );
        let rec = s.get(&job.id).unwrap().unwrap();
        assert_eq!((rec.state, rec.progress_percent), (State::Succeeded, 100.0));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn list_filters_and_pages_newest_first() {
        let dir = tmp("list");
        let (s, _) = SqliteStore::open(&dir).unwrap();
        let ids: Vec<String> = (0..5)
            .map(|k| {
                let owner = if k % 2 == 0 { "alice" } else { "bob" };
                s.submit(owner, &spec(&format!("e{k}"), 0, "sim"), 1)
                    .unwrap()
                    .id
            })
            .collect();
        let page = |before, owner: Option<&str>| {
            s.list(&ListFilter {
                owner: owner.map(str::to_string),
                before_seq: before,
                limit: 2,
                ..Default::default()
            })
            .unwrap()
        };
        let first = page(None, None);
        assert_eq!(
            first.iter().map(|r| &r.id).collect::<Vec<_>>(),
            [&ids[4], &ids[3]]
        );
        let second = page(Some(first[1].seq), None);
        assert_eq!(
            second.iter().map(|r| &r.id).collect::<Vec<_>>(),
            [&ids[2], &ids[1]]
        );
        let alice = page(None, Some("alice"));
        assert!(alice.iter().all(|r| r.owner == "alice"));
        s.cancel(&ids[0]).unwrap();
        let cancelled = s
            .list(&ListFilter {
                state: Some(State::Cancelled),
                limit: 10,
                ..Default::default()
            })
            .unwrap();
        assert_eq!(cancelled.len(), 1);
        assert_eq!(cancelled[0].id, ids[0]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
