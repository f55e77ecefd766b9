//! The scale-out store: the same queue on PostgreSQL, shared by several `torqued serve`
//! replicas. Series are kept in the database (`BYTEA`, the layout of [`crate::experiment::series`])
//! so replicas need no shared disk.
//!
//! Claiming: `SELECT … FOR UPDATE SKIP LOCKED` picks the next runnable experiment without waiting
//! for another replica's claim, and sets a **lease** (`lease_owner`, `lease_expires_ms`) that the
//! runner renews with every progress update. An experiment whose lease ran out (its replica died
//! or hung) is claimed again by whoever looks next if it is simulated (attempts + 1; its stored
//! runs are kept), or failed "interrupted" if it ran on hardware. Progress, runs and the end are
//! written only by the lease holder, so a replica that lost its lease cannot overwrite the new
//! holder's work. Nothing is recovered when a replica starts: the others may be running.
//! Leases are compared — and every time stored — on the database's clock (`now()`), never a
//! replica's: a replica whose clock is off by more than the lease would otherwise take fresh
//! leases over (a simulated run twice, a hardware run failed) or renew its own into the past.
//!
//! Connections: one `postgres::Client` per store behind a mutex (every call is one short
//! transaction). The URL is libpq-style, e.g. `postgres://torqued@db.lab:5432/torqued`; TLS to
//! the database is not built (`NoTls`): keep the database on the replicas' private network.

use std::sync::Mutex;
use std::time::Duration;

use ::postgres::{Client, NoTls, Row};
use prost::Message as _;

use crate::closed_loop::Recording;
use crate::experiment::series;
use crate::wire::proto::v1 as pb;

use super::{new_id, now_ms, ListFilter, Record, RunRow, State, Store, StoreError, INTERRUPTED};

/// The schema, one script per version, applied under an advisory lock (replicas that start
/// together migrate once).
const MIGRATIONS: &[&str] = &[
    // 1: the queue with leases, and the runs with their series.
    "CREATE TABLE experiments (
        seq BIGSERIAL PRIMARY KEY,
        id TEXT NOT NULL UNIQUE,
        owner TEXT NOT NULL,
        name TEXT NOT NULL,
        target TEXT NOT NULL,
        priority INTEGER NOT NULL,
        not_before_ms BIGINT NOT NULL,
        spec BYTEA NOT NULL,
        state TEXT NOT NULL CHECK (state IN ('queued','running','succeeded','failed','cancelled')),
        reason TEXT NOT NULL DEFAULT '',
        runs_total INTEGER NOT NULL,
        runs_done INTEGER NOT NULL DEFAULT 0,
        progress DOUBLE PRECISION NOT NULL DEFAULT 0,
        cancel_requested BOOLEAN NOT NULL DEFAULT FALSE,
        attempts INTEGER NOT NULL DEFAULT 0,
        submitted_ms BIGINT NOT NULL,
        started_ms BIGINT NOT NULL DEFAULT 0,
        finished_ms BIGINT NOT NULL DEFAULT 0,
        lease_owner TEXT NOT NULL DEFAULT '',
        lease_expires_ms BIGINT NOT NULL DEFAULT 0
    );
    CREATE INDEX experiments_queue ON experiments (state, priority DESC, seq);
    CREATE TABLE runs (
        experiment_id TEXT NOT NULL REFERENCES experiments (id),
        idx INTEGER NOT NULL,
        controller INTEGER NOT NULL,
        repetition INTEGER NOT NULL,
        metrics TEXT NOT NULL,
        warnings TEXT NOT NULL,
        series BYTEA NOT NULL,
        PRIMARY KEY (experiment_id, idx)
    );",
    // 2: series stored uncompressed out of line, so a chunk of one (`substring`) reads only its
    // own TOAST pages instead of decompressing the value from its start (new rows only).
    "ALTER TABLE runs ALTER COLUMN series SET STORAGE EXTERNAL;",
    // 3: tuning jobs, shared by every replica's workers: who scores which candidate (a row
    // stays once its candidate is stored, naming who scored it; a candidate has an empty
    // series: none is stored).
    "ALTER TABLE experiments ADD COLUMN shared BOOLEAN NOT NULL DEFAULT FALSE;
    CREATE TABLE candidate_claims (
        experiment_id TEXT NOT NULL REFERENCES experiments (id),
        idx INTEGER NOT NULL,
        holder TEXT NOT NULL,
        expires_ms BIGINT NOT NULL,
        takeovers INTEGER NOT NULL DEFAULT 0,
        PRIMARY KEY (experiment_id, idx)
    );",
];

/// The database's clock in ms since the Unix epoch: every time the store compares or stamps is
/// this one, so replicas whose clocks disagree (by more than `lease_s`, say) still agree on whose
/// lease has run out. `now()` is the transaction's start: one instant for a whole claim.
const DB_NOW_MS: &str = "(EXTRACT(EPOCH FROM now()) * 1000)::BIGINT";

/// Any constant: the key of the advisory lock that serialises migrations.
const MIGRATION_LOCK: i64 = 0x0074_6f72_7175_6564;

const COLUMNS: &str = "seq, id, owner, spec, state, reason, progress, runs_done, runs_total, \
                       cancel_requested, attempts, submitted_ms, started_ms, finished_ms";

/// The PostgreSQL store of one replica.
pub struct PgStore {
    client: Mutex<Client>,
    /// This replica's name in `lease_owner`.
    replica: String,
    lease: Duration,
    /// How far this replica's wall clock is off the true time, ms (tests inject skew: the
    /// store's own comparisons are on the database's clock and must not care).
    clock_offset_ms: i64,
}

fn record(row: &Row) -> Result<Record, StoreError> {
    let spec: Vec<u8> = row.try_get(3)?;
    let state: String = row.try_get(4)?;
    let id: String = row.try_get(1)?;
    Ok(Record {
        seq: row.try_get(0)?,
        spec: pb::ExperimentSpec::decode(spec.as_slice())
            .map_err(|e| StoreError::Corrupt(format!("experiment {id}: spec: {e}")))?,
        id,
        owner: row.try_get(2)?,
        state: State::parse(&state)?,
        reason: row.try_get(5)?,
        progress_percent: row.try_get(6)?,
        runs_done: row.try_get::<_, i32>(7)? as u32,
        runs_total: row.try_get::<_, i32>(8)? as u32,
        cancel_requested: row.try_get(9)?,
        attempts: row.try_get::<_, i32>(10)? as u32,
        submitted_ms: row.try_get(11)?,
        started_ms: row.try_get(12)?,
        finished_ms: row.try_get(13)?,
    })
}

impl PgStore {
    /// Connects, migrates, and names this replica. `lease`: how long a claim lasts without a
    /// progress update before another replica may take the experiment over.
    pub fn connect(url: &str, lease: Duration) -> Result<Self, StoreError> {
        let mut client = Client::connect(url, NoTls)?;
        migrate(&mut client)?;
        let replica = format!(
            "{}-{}",
            std::env::var("HOSTNAME").unwrap_or_else(|_| "replica".into()),
            new_id()?.trim_start_matches("exp-")
        );
        Ok(Self {
            client: Mutex::new(client),
            replica,
            lease,
            clock_offset_ms: 0,
        })
    }

    /// For tests: this replica's wall clock reads `offset_ms` off the true time, as a host whose
    /// clock drifted would. Nothing the store decides depends on it (leases, earliest starts
    /// and the stored times are the database's); the tests show that.
    pub fn with_clock_offset_ms(mut self, offset_ms: i64) -> Self {
        self.clock_offset_ms = offset_ms;
        self
    }

    /// This replica's wall clock, ms since the Unix epoch (what its scheduler passes to
    /// [`Store::claim`]).
    pub fn clock_ms(&self) -> i64 {
        now_ms() + self.clock_offset_ms
    }

    /// This replica's lease owner name.
    pub fn replica(&self) -> &str {
        &self.replica
    }

    fn client(&self) -> std::sync::MutexGuard<'_, Client> {
        // A panic mid-call leaves no transaction open: the server rolls it back.
        self.client.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A worker's name in `candidate_claims.holder`: `REPLICA#WORKER`.
    fn holder(&self, worker: &str) -> String {
        format!("{}#{worker}", self.replica)
    }

    fn lease_ms(&self) -> i64 {
        self.lease.as_millis() as i64
    }
}

fn migrate(client: &mut Client) -> Result<(), StoreError> {
    let mut tx = client.transaction()?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])?;
    tx.batch_execute("CREATE TABLE IF NOT EXISTS torqued_schema (version INTEGER NOT NULL)")?;
    let version: i32 = match tx.query_opt("SELECT version FROM torqued_schema", &[])? {
        Some(r) => r.try_get(0)?,
        None => {
            tx.execute("INSERT INTO torqued_schema (version) VALUES (0)", &[])?;
            0
        }
    };
    if version as usize > MIGRATIONS.len() {
        return Err(StoreError::TooNew {
            found: i64::from(version),
            known: MIGRATIONS.len(),
        });
    }
    for (k, script) in MIGRATIONS.iter().enumerate().skip(version as usize) {
        tx.batch_execute(script)?;
        tx.execute(
            "UPDATE torqued_schema SET version = $1",
            &[&((k + 1) as i32)],
        )?;
    }
    tx.commit()?;
    Ok(())
}

impl Store for PgStore {
    fn submit(
        &self,
        owner: &str,
        spec: &pb::ExperimentSpec,
        runs_total: u32,
    ) -> Result<Record, StoreError> {
        let id = new_id()?;
        let row = self.client().query_one(
            &format!(
                "INSERT INTO experiments (id, owner, name, target, priority, not_before_ms, spec, state, runs_total, submitted_ms, shared)
                 VALUES ($1, $2, $3, $4, $5, $6, $7, 'queued', $8, {DB_NOW_MS}, $9) RETURNING {COLUMNS}"
            ),
            &[
                &id,
                &owner,
                &spec.name,
                &spec.target,
                &spec.priority,
                &spec.not_before_unix_ms,
                &spec.encode_to_vec(),
                &(runs_total as i32),
                &spec.tune.is_some(),
            ],
        )?;
        record(&row)
    }

    fn get(&self, id: &str) -> Result<Option<Record>, StoreError> {
        let row = self.client().query_opt(
            &format!("SELECT {COLUMNS} FROM experiments WHERE id = $1"),
            &[&id],
        )?;
        row.as_ref().map(record).transpose()
    }

    fn list(&self, f: &ListFilter) -> Result<Vec<Record>, StoreError> {
        let rows = self.client().query(
            &format!(
                "SELECT {COLUMNS} FROM experiments
                 WHERE ($1::TEXT IS NULL OR state = $1) AND ($2::TEXT IS NULL OR target = $2)
                   AND ($3::TEXT IS NULL OR owner = $3) AND ($4::BIGINT IS NULL OR seq < $4)
                 ORDER BY seq DESC LIMIT $5"
            ),
            &[
                &f.state.map(|s| s.as_str()),
                &f.target,
                &f.owner,
                &f.before_seq,
                &i64::from(f.limit),
            ],
        )?;
        rows.iter().map(record).collect()
    }

    /// `_now_ms` is not used: leases and earliest starts are compared on the database's clock.
    fn claim(&self, target: &str, _now_ms: i64) -> Result<Option<Record>, StoreError> {
        let mut client = self.client();
        let mut tx = client.transaction()?;
        // Whatever ran out of lease: a cancel asked for wins; hardware is never retried.
        tx.execute(
            &format!(
                "UPDATE experiments SET state = 'cancelled', reason = 'cancelled by its owner', finished_ms = {DB_NOW_MS}
                 WHERE state = 'running' AND lease_expires_ms < {DB_NOW_MS} AND cancel_requested"
            ),
            &[],
        )?;
        tx.execute(
            &format!(
                "UPDATE experiments SET state = 'failed', reason = $1, finished_ms = {DB_NOW_MS}
                 WHERE state = 'running' AND lease_expires_ms < {DB_NOW_MS} AND target <> 'sim'"
            ),
            &[&INTERRUPTED],
        )?;
        let row = tx.query_opt(
            &format!(
                "WITH next AS (
                    SELECT id FROM experiments
                    WHERE target = $1 AND not_before_ms <= {DB_NOW_MS}
                      AND (state = 'queued' OR (state = 'running' AND lease_expires_ms < {DB_NOW_MS}))
                    ORDER BY priority DESC, seq
                    LIMIT 1
                    FOR UPDATE SKIP LOCKED)
                 UPDATE experiments e SET state = 'running', attempts = e.attempts + 1, started_ms = {DB_NOW_MS},
                        lease_owner = $2, lease_expires_ms = {DB_NOW_MS} + $3
                 FROM next WHERE e.id = next.id
                 RETURNING {}",
                COLUMNS
                    .split(", ")
                    .map(|c| format!("e.{}", c.trim()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
            &[&target, &self.replica, &self.lease_ms()],
        )?;
        tx.commit()?;
        row.as_ref().map(record).transpose()
    }

    fn next_start_ms(&self, target: &str) -> Result<Option<i64>, StoreError> {
        let row = self.client().query_one(
            "SELECT MIN(not_before_ms) FROM experiments WHERE state = 'queued' AND target = $1",
            &[&target],
        )?;
        Ok(row.try_get(0)?)
    }

    fn set_progress(&self, id: &str, percent: f64) -> Result<bool, StoreError> {
        let n = self.client().execute(
            &format!(
                "UPDATE experiments SET progress = $2, lease_expires_ms = {DB_NOW_MS} + $3
                 WHERE id = $1 AND state = 'running' AND lease_owner = $4"
            ),
            &[&id, &percent, &self.lease_ms(), &self.replica],
        )?;
        Ok(n == 1)
    }

    fn add_run(
        &self,
        id: &str,
        run: &RunRow,
        recording: &Recording,
        percent: f64,
    ) -> Result<(), StoreError> {
        let warnings =
            serde_json::to_string(&run.warnings).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let mut client = self.client();
        let mut tx = client.transaction()?;
        let ours = tx.execute(
            &format!(
                "UPDATE experiments SET lease_expires_ms = {DB_NOW_MS} + $2
                 WHERE id = $1 AND state = 'running' AND lease_owner = $3"
            ),
            &[&id, &self.lease_ms(), &self.replica],
        )?;
        if ours == 1 {
            tx.execute(
                "INSERT INTO runs (experiment_id, idx, controller, repetition, metrics, warnings, series)
                 VALUES ($1, $2, $3, $4, $5, $6, $7) ON CONFLICT (experiment_id, idx) DO NOTHING",
                &[
                    &id,
                    &(run.index as i32),
                    &(run.controller as i32),
                    &(run.repetition as i32),
                    &run.metrics_json,
                    &warnings,
                    &series::encode(recording),
                ],
            )?;
            tx.execute(
                "UPDATE experiments SET runs_done = (SELECT COUNT(*) FROM runs WHERE experiment_id = $1), progress = $2
                 WHERE id = $1",
                &[&id, &percent],
            )?;
        }
        tx.commit()?;
        Ok(())
    }

    fn runs(&self, id: &str) -> Result<Vec<RunRow>, StoreError> {
        let rows = self.client().query(
            "SELECT idx, controller, repetition, metrics, warnings FROM runs
             WHERE experiment_id = $1 ORDER BY idx",
            &[&id],
        )?;
        rows.iter()
            .map(|r| {
                let index = r.try_get::<_, i32>(0)? as u32;
                let warnings: String = r.try_get(4)?;
                Ok(RunRow {
                    index,
                    controller: r.try_get::<_, i32>(1)? as u32,
                    repetition: r.try_get::<_, i32>(2)? as u32,
                    metrics_json: r.try_get(3)?,
                    warnings: serde_json::from_str(&warnings).map_err(|e| {
                        StoreError::Corrupt(format!("{id} run {index}: warnings: {e}"))
                    })?,
                })
            })
            .collect()
    }

    fn series_header(&self, id: &str, index: u32) -> Result<Option<series::Header>, StoreError> {
        let row = self.client().query_opt(
            "SELECT substring(series FROM 1 FOR $3), octet_length(series) FROM runs
             WHERE experiment_id = $1 AND idx = $2 AND octet_length(series) > 0",
            &[&id, &(index as i32), &(series::HEADER_BYTES as i32)],
        )?;
        row.map(|r| {
            let head: Vec<u8> = r.try_get(0)?;
            let len: i32 = r.try_get(1)?;
            Ok(series::parse_header(
                &head,
                len as u64,
                &format!("{id} run {index}"),
            )?)
        })
        .transpose()
    }

    fn series_bytes(
        &self,
        id: &str,
        index: u32,
        offset: u64,
        len: usize,
    ) -> Result<Vec<u8>, StoreError> {
        let too_far =
            || StoreError::Corrupt(format!("{id} run {index}: offset {offset} out of range"));
        // substring counts from 1; a series is one BYTEA value (< 1 GB).
        let from = i32::try_from(offset + 1).map_err(|_| too_far())?;
        let count = i32::try_from(len).map_err(|_| too_far())?;
        let row = self.client().query_opt(
            "SELECT substring(series FROM $3 FOR $4) FROM runs WHERE experiment_id = $1 AND idx = $2",
            &[&id, &(index as i32), &from, &count],
        )?;
        let row = row.ok_or_else(|| {
            StoreError::Corrupt(format!("{id} run {index}: no series (the run is gone)"))
        })?;
        Ok(row.try_get(0)?)
    }

    fn finish(&self, id: &str, state: State, reason: &str) -> Result<(), StoreError> {
        self.client().execute(
            &format!(
                "UPDATE experiments SET state = $2, reason = $3, finished_ms = {DB_NOW_MS},
                        progress = CASE WHEN $2 = 'succeeded' THEN 100.0 ELSE progress END
                 WHERE id = $1 AND state = 'running' AND lease_owner = $4"
            ),
            &[&id, &state.as_str(), &reason, &self.replica],
        )?;
        Ok(())
    }

    fn cancel(&self, id: &str) -> Result<Option<Record>, StoreError> {
        {
            let mut client = self.client();
            let mut tx = client.transaction()?;
            tx.execute(
                &format!(
                    "UPDATE experiments SET state = 'cancelled', reason = 'cancelled by its owner', finished_ms = {DB_NOW_MS}
                     WHERE id = $1 AND state = 'queued'"
                ),
                &[&id],
            )?;
            tx.execute(
                "UPDATE experiments SET cancel_requested = TRUE WHERE id = $1 AND state = 'running'",
                &[&id],
            )?;
            tx.commit()?;
        }
        self.get(id)
    }

    fn shared_running(&self, target: &str) -> Result<Vec<Record>, StoreError> {
        let rows = self.client().query(
            &format!(
                "SELECT {COLUMNS} FROM experiments WHERE state = 'running' AND shared AND target = $1
                 ORDER BY priority DESC, seq"
            ),
            &[&target],
        )?;
        rows.iter().map(record).collect()
    }

    /// A concurrent claim of the same candidate waits for the other's insert to commit, then
    /// finds its claim live and takes nothing.
    fn claim_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError> {
        let n = self.client().execute(
            &format!(
                "INSERT INTO candidate_claims (experiment_id, idx, holder, expires_ms)
                 SELECT $1, $2, $3, {DB_NOW_MS} + $4
                 WHERE EXISTS (SELECT 1 FROM experiments WHERE id = $1 AND state = 'running')
                   AND NOT EXISTS (SELECT 1 FROM runs WHERE experiment_id = $1 AND idx = $2)
                 ON CONFLICT (experiment_id, idx) DO UPDATE
                   SET holder = EXCLUDED.holder, expires_ms = EXCLUDED.expires_ms,
                       takeovers = candidate_claims.takeovers + 1
                   WHERE candidate_claims.expires_ms < {DB_NOW_MS}"
            ),
            &[&id, &(index as i32), &self.holder(worker), &self.lease_ms()],
        )?;
        Ok(n == 1)
    }

    fn renew_candidate(&self, id: &str, index: u32, worker: &str) -> Result<bool, StoreError> {
        let mut client = self.client();
        let mut tx = client.transaction()?;
        let n = tx.execute(
            &format!(
                "UPDATE candidate_claims SET expires_ms = {DB_NOW_MS} + $4
                 WHERE experiment_id = $1 AND idx = $2 AND holder = $3
                   AND EXISTS (SELECT 1 FROM experiments WHERE id = $1 AND state = 'running')"
            ),
            &[&id, &(index as i32), &self.holder(worker), &self.lease_ms()],
        )?;
        // Any replica working on a shared experiment keeps it from being taken over as dead.
        tx.execute(
            &format!(
                "UPDATE experiments SET lease_expires_ms = {DB_NOW_MS} + $2 WHERE id = $1 AND state = 'running'"
            ),
            &[&id, &self.lease_ms()],
        )?;
        tx.commit()?;
        Ok(n == 1)
    }

    fn add_candidate(&self, id: &str, run: &RunRow) -> Result<bool, StoreError> {
        let warnings =
            serde_json::to_string(&run.warnings).map_err(|e| StoreError::Corrupt(e.to_string()))?;
        let mut client = self.client();
        let mut tx = client.transaction()?;
        let running = tx.execute(
            &format!(
                "UPDATE experiments SET lease_expires_ms = {DB_NOW_MS} + $2 WHERE id = $1 AND state = 'running'"
            ),
            &[&id, &self.lease_ms()],
        )?;
        let mut stored = 0;
        if running == 1 {
            stored = tx.execute(
                "INSERT INTO runs (experiment_id, idx, controller, repetition, metrics, warnings, series)
                 VALUES ($1, $2, $3, $4, $5, $6, ''::BYTEA) ON CONFLICT (experiment_id, idx) DO NOTHING",
                &[
                    &id,
                    &(run.index as i32),
                    &(run.controller as i32),
                    &(run.repetition as i32),
                    &run.metrics_json,
                    &warnings,
                ],
            )?;
            if stored == 1 {
                tx.execute(
                    "UPDATE experiments SET runs_done = c.n, progress = 100.0 * c.n / GREATEST(runs_total, 1)
                     FROM (SELECT COUNT(*)::INTEGER AS n FROM runs WHERE experiment_id = $1) c
                     WHERE id = $1",
                    &[&id],
                )?;
            }
        }
        tx.commit()?;
        Ok(stored == 1)
    }

    fn finish_shared(&self, id: &str, state: State, reason: &str) -> Result<bool, StoreError> {
        let n = self.client().execute(
            &format!(
                "UPDATE experiments SET state = $2, reason = $3, finished_ms = {DB_NOW_MS},
                        progress = CASE WHEN $2 = 'succeeded' THEN 100.0 ELSE progress END
                 WHERE id = $1 AND state = 'running'"
            ),
            &[&id, &state.as_str(), &reason],
        )?;
        Ok(n == 1)
    }

    fn candidate_claims(&self, id: &str) -> Result<Vec<(u32, String, u32)>, StoreError> {
        let rows = self.client().query(
            "SELECT idx, holder, takeovers FROM candidate_claims WHERE experiment_id = $1 ORDER BY idx",
            &[&id],
        )?;
        rows.iter()
            .map(|r| {
                Ok((
                    r.try_get::<_, i32>(0)? as u32,
                    r.try_get(1)?,
                    r.try_get::<_, i32>(2)? as u32,
                ))
            })
            .collect()
    }
}
