//! The PostgreSQL backend: a pool of connections to one database that several coordinator
//! replicas share.
//!
//! # Transactions
//!
//! - Every write request runs in a transaction of its own at SERIALIZABLE, so what it read
//!   stays true until it commits, whatever the other replicas do (the workflow decides on
//!   reads; e.g. two completions of a study's last jobs on two replicas cannot both miss the
//!   study's end). When PostgreSQL cannot serialize it (40001) or picks it as a deadlock
//!   victim (40P01), the whole request runs again from its start, a bounded number of times,
//!   in [`PgStore::retrying`], the one place that retries ([`errors`] says which errors). Its
//!   effects are counted by the caller after the commit that took.
//! - Claims run at READ COMMITTED: the claim statement leases the first claimable row that no
//!   other claim holds (`FOR UPDATE SKIP LOCKED`), so concurrent claims on any replica neither
//!   wait for each other nor take the same job, and cannot fail to serialize. A claim that
//!   must bury a job whose spec cannot be read (the workflow then writes its cascade) is
//!   rolled back and run again at SERIALIZABLE.
//! - A claim's commit waits for no WAL flush (`SET LOCAL synchronous_commit = off`, for that
//!   transaction only: the server's setting stays on, and every other write waits for its
//!   flush, completions first of all, and so does a claim that buries a job). A claim changes
//!   only a lease, and nothing recorded after it can outlive it: the WAL is flushed in order,
//!   so the flush of any later commit (the job's own completion, to begin with) makes the
//!   claim durable too, and an acknowledged completion, failure or release is never lost. What
//!   a crash of the PostgreSQL server can lose is the last claims (at most
//!   3 × `wal_writer_delay`, 600 ms by default) that no flushed commit followed: their jobs
//!   are claimable again as before, and the worker holding such a lease is fenced at its next
//!   heartbeat or completion (its token is unknown), as after its lease expired. This halves
//!   the WAL flushes of a job (its claim's, its completion's), which bound the throughput on
//!   a disk whose flush takes milliseconds; [`crate::Config::flush_claims`] flushes claims
//!   as well.
//! - Heartbeats are one fenced `UPDATE` (then reads only), safe at READ COMMITTED.
//! - Reads run in a `REPEATABLE READ READ ONLY` transaction: one snapshot each.
//! - The reaper and pruning take a transaction-scoped advisory lock first
//!   (`pg_try_advisory_xact_lock`): with N replicas one pass runs at a time and the others skip
//!   theirs; their statements are safe under concurrency regardless (fenced, SERIALIZABLE).
//! - Group commit: concurrent claims share one READ COMMITTED transaction and concurrent
//!   completions one SERIALIZABLE transaction ([`batch`]), one commit for many requests; a
//!   batch any of whose requests fails is rolled back and each of its requests runs again
//!   alone, as above. The claims waiting at once are even one request of their batch, and
//!   one statement when they can be ([`workflow::claims::claim_many`]). `max_write_batch = 1`
//!   turns it off.
//! - A request is answered after its `COMMIT` returned: with the server's default
//!   `synchronous_commit = on` that is after the commit record was flushed.
//! - A job made claimable through one replica wakes the claimers waiting on the others
//!   (`LISTEN`/`NOTIFY`, [`announce`]).
//! - A lost connection fails the request with [`StoreError::Unavailable`] (503 with
//!   `Retry-After`); the pool opens new connections as the server comes back.
//!
//! # Start
//!
//! `migrations/postgres` is applied on a connection of its own under sqlx's advisory lock, so
//! two replicas starting at once apply it once (the second waits, then finds it applied); a
//! database whose schema is newer than this binary's is refused ([`errors::open_error`]).

use std::future::Future;
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgPool, PgPoolOptions};
use sqlx::{Connection, PgConnection, Postgres, Transaction};

use opesel_protocol::datasets::{DatasetInfo, SimulateRequest};
use opesel_protocol::jobs::{
    ArtifactInfo, ClaimedJob, CompleteRequest, CompleteResponse, FailRequest, FailResponse,
    HeartbeatRequest, HeartbeatResponse, JobInfo, JobState, ReleaseRequest, ReleaseResponse,
};
use opesel_protocol::simulations::{Simulation, SimulationId};
use opesel_protocol::studies::{StudyList, StudySpec, StudyStatus};
use opesel_protocol::views::WorkerView;
use opesel_protocol::{ArtifactHash, JobId, StudyId};

use super::{
    ClaimParams, LogStats, NewDataset, ReapStats, Store, StoreError, StoreFuture, StoreResult,
    StoredArtifact,
};
use crate::metrics::Metrics;
use crate::report::ReportInputs;
use crate::workflow::{self, model::Applied, Effects, Rules};

mod announce;
mod artifacts;
mod batch;
mod errors;
mod maintenance;
mod reads;
mod rows;
mod simulations;
mod tx;
mod views;

use batch::{Batched, Batcher};
use tx::PgTx;

static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

/// The newest schema version this binary knows.
pub(crate) fn latest_schema_version() -> i64 {
    MIGRATOR.iter().map(|m| m.version).max().unwrap_or(0)
}

/// Connections per coordinator process.
const POOL_SIZE: u32 = 16;

/// Claim transactions of one coordinator at once ([`batch`]). One: measured with 4 (and 2
/// completion runners) on 2 busy cores, the runners split the queue into batches of 1.09 on
/// average and the coordinator was slower than without batching (0.87×); one runner lets
/// the queue grow while its batch runs (5 requests a batch, 1.08×, half the coordinator's
/// CPU per job).
const CLAIM_RUNNERS: usize = 1;

/// Completion transactions of one coordinator at once ([`batch`]); see [`CLAIM_RUNNERS`].
/// Completions of one study may also fail to serialize against each other's batch (then
/// both batches' requests run again alone).
const COMPLETION_RUNNERS: usize = 1;

/// How long a request waits for a free connection (or for a new one to open) before it is
/// answered with 503.
const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(5);

/// How long opening the first connection at start may take.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(15);

/// Most times a request is run again after a serialization failure or a deadlock.
const MAX_CONFLICT_RETRIES: u32 = 30;

/// The isolation level of a transaction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Isolation {
    Serializable,
    ReadCommitted,
}

impl Isolation {
    fn begin(self) -> &'static str {
        match self {
            Isolation::Serializable => "BEGIN ISOLATION LEVEL SERIALIZABLE",
            Isolation::ReadCommitted => "BEGIN ISOLATION LEVEL READ COMMITTED",
        }
    }
}

/// How a claim transaction opens: READ COMMITTED, its commit flushed or not (see the module's
/// doc). One simple query, so the setting costs no round trip.
fn claim_begin(flush_claims: bool) -> &'static str {
    if flush_claims {
        Isolation::ReadCommitted.begin()
    } else {
        "BEGIN ISOLATION LEVEL READ COMMITTED; SET LOCAL synchronous_commit = off"
    }
}

/// One snapshot for a read of several statements.
pub(super) async fn snapshot(pool: &PgPool) -> sqlx::Result<Transaction<'static, Postgres>> {
    pool.begin_with("BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY")
        .await
}

/// The PostgreSQL store.
pub struct PgStore {
    pool: PgPool,
    rules: Rules,
    /// This coordinator's name in announcements (it ignores its own).
    replica: String,
    /// The queue of the announcer task ([`announce`]).
    announcements: tokio::sync::mpsc::Sender<()>,
    /// How claim transactions open ([`claim_begin`]).
    claim_begin: &'static str,
    /// Claims waiting to be run together ([`PgStore::claim`]).
    pending_claims: Arc<std::sync::Mutex<Vec<PendingClaim>>>,
    /// The coordinator's figures (how many claims a batch held).
    metrics: Arc<Metrics>,
    /// Group commit of claims, and of completions ([`batch`]); none with batches of one.
    batchers: Option<(Batcher, Batcher)>,
    /// The announcer and listener tasks, stopped at close.
    tasks: std::sync::Mutex<Vec<tokio::task::JoinHandle<()>>>,
}

/// Runs `$body` (an expression that may use `.await?`) with `$tx`, a [`PgTx`] on a fresh
/// transaction at `$level`, commits, and runs it all again on a serialization failure
/// ([`PgStore::retrying`]). Everything the body captures must be a reference or `Copy`, as
/// it may run more than once.
macro_rules! in_tx {
    ($store:ident, $level:expr, |$tx:ident| $body:expr) => {
        $store.retrying(move || async move {
            let mut conn = $store.pool.begin_with($level.begin()).await?;
            let out = {
                let $tx = &mut PgTx(&mut *conn);
                $body
            };
            conn.commit().await?;
            Ok::<_, StoreError>(out)
        })
    };
}

impl PgStore {
    /// Connects to the database at `url` (`postgres://USER@HOST:PORT/DB`), applies pending
    /// migrations and opens the pool. Every failure is one line ([`StoreError::Open`]) naming
    /// the URL without its password. Claims and completions are group-committed up to
    /// `max_batch` requests per transaction (1: each its own transaction), counted in
    /// `metrics`' write-batch figures; claims' commits are flushed only with `flush_claims`.
    pub async fn open(
        url: &str,
        rules: Rules,
        max_batch: usize,
        flush_claims: bool,
        metrics: Arc<Metrics>,
    ) -> StoreResult<PgStore> {
        let shown = crate::dburl::DbUrl::Postgres(url.to_owned()).to_string();
        let fail = |e: StoreError| errors::open_error(&shown, e);
        let options = PgConnectOptions::from_str(url)
            .map_err(|e| fail(e.into()))?
            .application_name("opesel-coordinator")
            // The server's notices ("already exists, skipping") are not the coordinator's
            // news; warnings and errors still reach the log.
            .options([("client_min_messages", "warning")]);
        // Migrations run on a connection of their own, closed right after: the migrator's
        // advisory lock is held by the session, so closing it releases the lock even when a
        // migration failed.
        let mut conn = tokio::time::timeout(CONNECT_TIMEOUT, PgConnection::connect_with(&options))
            .await
            .map_err(|_| {
                fail(StoreError::Unavailable(format!(
                    "no answer within {}s",
                    CONNECT_TIMEOUT.as_secs()
                )))
            })?
            .map_err(|e| fail(e.into()))?;
        let migrated = MIGRATOR.run(&mut conn).await;
        let _ = conn.close().await;
        migrated.map_err(|e| fail(e.into()))?;
        let pool = PgPoolOptions::new()
            .max_connections(POOL_SIZE)
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect_with(options)
            .await
            .map_err(|e| fail(e.into()))?;
        let replica = uuid::Uuid::new_v4().to_string();
        let (announcements, announcer) = announce::spawn_announcer(pool.clone(), replica.clone());
        let mut tasks = vec![announcer];
        let store_metrics = metrics.clone();
        let batchers = (max_batch > 1).then(|| {
            let mut spawn = |begin, runners| {
                let (b, runs) = Batcher::spawn(
                    pool.clone(),
                    rules.clone(),
                    begin,
                    max_batch,
                    runners,
                    metrics.clone(),
                );
                tasks.extend(runs);
                b
            };
            let claims = spawn(claim_begin(flush_claims), CLAIM_RUNNERS);
            (
                claims,
                spawn(Isolation::Serializable.begin(), COMPLETION_RUNNERS),
            )
        });
        Ok(PgStore {
            pool,
            rules,
            replica,
            announcements,
            claim_begin: claim_begin(flush_claims),
            pending_claims: Arc::default(),
            metrics: store_metrics,
            batchers,
            tasks: std::sync::Mutex::new(tasks),
        })
    }

    /// Runs `attempt` until it does not fail with a serialization failure or a deadlock, at
    /// most [`MAX_CONFLICT_RETRIES`] more times, pausing a little longer (and at random) each
    /// time; then maps the error for the API ([`errors::classify`]).
    async fn retrying<T, F, Fut>(&self, mut attempt: F) -> StoreResult<T>
    where
        F: FnMut() -> Fut,
        Fut: Future<Output = StoreResult<T>>,
    {
        let mut conflicts = 0;
        loop {
            match attempt().await {
                Err(e) if errors::is_retryable(&e) && conflicts < MAX_CONFLICT_RETRIES => {
                    conflicts += 1;
                    tokio::time::sleep(conflict_pause(conflicts)).await;
                }
                r => return r.map_err(errors::classify),
            }
        }
    }

    /// One claim at `level`; `None` when a claim at READ COMMITTED had to bury a job and was
    /// rolled back (it runs again at SERIALIZABLE).
    async fn claim_at(
        &self,
        level: Isolation,
        params: &ClaimParams,
        now: i64,
    ) -> StoreResult<Option<Applied<Option<ClaimedJob>>>> {
        let begin = match level {
            Isolation::ReadCommitted => self.claim_begin,
            Isolation::Serializable => level.begin(),
        };
        let mut conn = self.pool.begin_with(begin).await?;
        let mut fx = Effects::default();
        let job = workflow::claims::claim(&mut PgTx(&mut conn), &self.rules, &mut fx, params, now)
            .await?;
        if level == Isolation::ReadCommitted && fx != Effects::default() {
            conn.rollback().await?;
            return Ok(None);
        }
        conn.commit().await?;
        Ok(Some(Applied {
            value: job,
            effects: fx,
        }))
    }

    /// Stops announcing and listening, and closes every connection.
    pub async fn close(&self) {
        let tasks = std::mem::take(&mut *self.tasks.lock().unwrap_or_else(|e| e.into_inner()));
        for task in tasks {
            task.abort();
        }
        self.pool.close().await;
    }
}

/// A claim waiting for the next claim batch: what it asks, when, and where its job goes
/// (`None` when the batch did not commit: it claims alone).
struct PendingClaim {
    params: ClaimParams,
    now: i64,
    reply: tokio::sync::oneshot::Sender<Option<ClaimedJob>>,
}

/// The claims waiting at once, run as ONE request of the claim batcher: its caller is the
/// first of them, and whoever comes while that request waits for its batch joins it. They
/// run when the batch does, at the latest of their times, as one call of
/// [`workflow::claims::claim_many`], and each gets its job after the commit; when the batch
/// did not commit, each claims alone. `None` when the batch did not commit (nor did anything
/// else of the claim).
async fn claim_together(
    claims: &Batcher,
    pending: &Arc<std::sync::Mutex<Vec<PendingClaim>>>,
    metrics: &Arc<Metrics>,
    params: &ClaimParams,
    now: i64,
) -> Option<Option<ClaimedJob>> {
    let (reply, mine) = tokio::sync::oneshot::channel();
    let leads = {
        let mut waiting = pending.lock().unwrap_or_else(|e| e.into_inner());
        waiting.push(PendingClaim {
            params: params.clone(),
            now,
            reply,
        });
        waiting.len() == 1
    };
    if leads {
        let (claims, pending, metrics) = (claims.clone(), pending.clone(), metrics.clone());
        // A task of its own: the claims that joined this one are answered even when this
        // request is dropped while they wait (its client went away).
        tokio::spawn(async move { lead(&claims, &pending, &metrics).await });
    }
    mine.await.ok()
}

/// Runs the claims waiting in `pending` as one request of `claims`, and answers them.
async fn lead(
    claims: &Batcher,
    pending: &Arc<std::sync::Mutex<Vec<PendingClaim>>>,
    metrics: &Metrics,
) {
    let lock = |p: &std::sync::Mutex<Vec<PendingClaim>>| {
        std::mem::take(&mut *p.lock().unwrap_or_else(|e| e.into_inner()))
    };
    {
        let queue = pending.clone();
        let batched = claims
            .run(move |conn, rules| {
                Box::pin(async move {
                    let taken = lock(&queue);
                    let now = taken.iter().map(|c| c.now).max().unwrap_or_default();
                    let asks: Vec<ClaimParams> = taken.iter().map(|c| c.params.clone()).collect();
                    let mut fx = Effects::default();
                    let jobs =
                        workflow::claims::claim_many(&mut PgTx(conn), rules, &mut fx, &asks, now)
                            .await?;
                    if fx != Effects::default() {
                        // It buried a job: that cascade runs alone, at SERIALIZABLE.
                        return Err(StoreError::Commit("a claim that buries".into()));
                    }
                    Ok(taken
                        .into_iter()
                        .map(|c| c.reply)
                        .zip(jobs)
                        .collect::<Vec<_>>())
                })
            })
            .await;
        match batched {
            Batched::Done(replies) => {
                Metrics::add(
                    &metrics.write_batch_requests,
                    replies.len().saturating_sub(1) as u64,
                );
                for (reply, job) in replies {
                    // The claimer may have gone away; its lease expires.
                    let _ = reply.send(job);
                }
            }
            // The claims it took were answered by dropping their replies; any that came
            // since (and whose own request may not run) claim alone as well.
            Batched::Alone => drop(lock(pending)),
        }
    }
}

/// The pause before the `n`th run of a request that conflicted: random, up to 2^n ms (at most
/// 256 ms), so conflicting replicas drift apart.
fn conflict_pause(n: u32) -> Duration {
    let cap = 1u64 << n.min(8);
    let r = (uuid::Uuid::new_v4().as_u128() as u64) % cap;
    Duration::from_millis(r + 1)
}

/// Maps a read's error for the API.
fn read<T>(r: StoreResult<T>) -> StoreResult<T> {
    r.map_err(errors::classify)
}

impl Store for PgStore {
    fn ready(&self) -> StoreFuture<'_, ()> {
        Box::pin(async move {
            let r = sqlx::query("SELECT 1 FROM _sqlx_migrations LIMIT 1")
                .fetch_optional(&self.pool)
                .await;
            read(r.map_err(StoreError::from)).map(|_| ())
        })
    }

    fn put_artifact(
        &self,
        hash: ArtifactHash,
        bytes: Vec<u8>,
        now: i64,
    ) -> StoreFuture<'_, ArtifactInfo> {
        Box::pin(async move {
            let (hash, bytes) = (&hash, &bytes[..]);
            in_tx!(self, Isolation::Serializable, |tx| {
                artifacts::put_artifact(tx.0, hash, bytes, now).await?
            })
            .await
        })
    }

    fn put_artifact_file(
        &self,
        hash: ArtifactHash,
        size: u64,
        now: i64,
    ) -> StoreFuture<'_, ArtifactInfo> {
        Box::pin(async move {
            let hash = &hash;
            in_tx!(self, Isolation::Serializable, |tx| {
                artifacts::put_artifact_file(tx.0, hash, size, now).await?
            })
            .await
        })
    }

    fn get_artifact(&self, hash: ArtifactHash) -> StoreFuture<'_, Option<StoredArtifact>> {
        Box::pin(async move { read(artifacts::get_artifact(&self.pool, hash).await) })
    }

    fn put_dataset(&self, dataset: NewDataset, now: i64) -> StoreFuture<'_, DatasetInfo> {
        Box::pin(async move {
            let dataset = &dataset;
            in_tx!(self, Isolation::Serializable, |tx| {
                artifacts::put_dataset(tx.0, dataset, now).await?
            })
            .await
        })
    }

    fn get_dataset(&self, id: ArtifactHash) -> StoreFuture<'_, Option<DatasetInfo>> {
        Box::pin(async move { read(artifacts::get_dataset(&self.pool, &id).await) })
    }

    fn create_study(&self, spec: StudySpec, now: i64) -> StoreFuture<'_, StudyId> {
        Box::pin(async move {
            let spec = &spec;
            in_tx!(self, Isolation::Serializable, |tx| {
                workflow::creation::create_study(tx, &self.rules, spec.clone(), now).await?
            })
            .await
        })
    }

    fn study_status(&self, id: StudyId) -> StoreFuture<'_, Option<StudyStatus>> {
        Box::pin(async move { read(reads::study_status(&self.pool, id).await) })
    }

    fn list_studies(&self, limit: u32, offset: u32) -> StoreFuture<'_, StudyList> {
        Box::pin(async move { read(views::list_studies(&self.pool, limit, offset).await) })
    }

    fn report_inputs(&self, id: StudyId) -> StoreFuture<'_, Option<ReportInputs>> {
        Box::pin(async move { read(reads::report_inputs(&self.pool, id).await) })
    }

    fn cancel_study(&self, id: StudyId, now: i64) -> StoreFuture<'_, bool> {
        Box::pin(async move {
            in_tx!(self, Isolation::Serializable, |tx| {
                workflow::cascade::cancel_study(tx, id, now).await?
            })
            .await
        })
    }

    fn retry_study(&self, id: StudyId, now: i64) -> StoreFuture<'_, Option<u64>> {
        Box::pin(async move {
            in_tx!(self, Isolation::Serializable, |tx| {
                workflow::retry::retry_study(tx, &self.rules, id, now).await?
            })
            .await
        })
    }

    fn claim(&self, params: ClaimParams, now: i64) -> StoreFuture<'_, Applied<Option<ClaimedJob>>> {
        Box::pin(async move {
            if let Some((claims, _)) = &self.batchers {
                let together =
                    claim_together(claims, &self.pending_claims, &self.metrics, &params, now);
                if let Some(job) = together.await {
                    return Ok(Applied {
                        value: job,
                        effects: Effects::default(),
                    });
                }
            }
            let params = &params;
            let first = self
                .retrying(move || self.claim_at(Isolation::ReadCommitted, params, now))
                .await?;
            match first {
                Some(claimed) => Ok(claimed),
                None => {
                    self.retrying(move || async move {
                        self.claim_at(Isolation::Serializable, params, now)
                            .await?
                            .ok_or_else(|| StoreError::Commit("claim not run".into()))
                    })
                    .await
                }
            }
        })
    }

    fn heartbeat(
        &self,
        job: JobId,
        req: HeartbeatRequest,
        now: i64,
    ) -> StoreFuture<'_, HeartbeatResponse> {
        // One fenced UPDATE; when it matches nothing, only reads follow.
        Box::pin(async move {
            let req = &req;
            in_tx!(self, Isolation::ReadCommitted, |tx| {
                workflow::leases::heartbeat(tx, &self.rules, job, req, now).await?
            })
            .await
        })
    }

    fn complete(
        &self,
        job: JobId,
        req: CompleteRequest,
        now: i64,
    ) -> StoreFuture<'_, Applied<(CompleteResponse, bool)>> {
        Box::pin(async move {
            if let Some((_, completions)) = &self.batchers {
                let r = req.clone();
                let batched = completions
                    .run(move |conn, rules| {
                        Box::pin(async move {
                            let mut fx = Effects::default();
                            let mut tx = PgTx(conn);
                            let value = workflow::completion::complete(
                                &mut tx, rules, &mut fx, job, &r, now,
                            )
                            .await?;
                            Ok(Applied { value, effects: fx })
                        })
                    })
                    .await;
                if let Batched::Done(done) = batched {
                    return Ok(done);
                }
            }
            let req = &req;
            in_tx!(self, Isolation::Serializable, |tx| {
                let mut fx = Effects::default();
                let value =
                    workflow::completion::complete(tx, &self.rules, &mut fx, job, req, now).await?;
                Applied { value, effects: fx }
            })
            .await
        })
    }

    fn fail(
        &self,
        job: JobId,
        req: FailRequest,
        now: i64,
    ) -> StoreFuture<'_, Applied<FailResponse>> {
        Box::pin(async move {
            let req = &req;
            in_tx!(self, Isolation::Serializable, |tx| {
                let mut fx = Effects::default();
                let value = workflow::leases::fail(tx, &self.rules, &mut fx, job, req, now).await?;
                Applied { value, effects: fx }
            })
            .await
        })
    }

    fn release(
        &self,
        job: JobId,
        req: ReleaseRequest,
        now: i64,
    ) -> StoreFuture<'_, ReleaseResponse> {
        Box::pin(async move {
            let req = &req;
            in_tx!(self, Isolation::Serializable, |tx| {
                workflow::leases::release(tx, job, req, now).await?
            })
            .await
        })
    }

    fn reap_expired(&self, now: i64) -> StoreFuture<'_, Applied<ReapStats>> {
        Box::pin(async move {
            // One bounded batch per transaction; a replica that finds another replica's
            // reaper at work leaves the pass to it.
            let mut stats = ReapStats::default();
            let mut effects = Effects::default();
            loop {
                let (batch, fx, more) = in_tx!(self, Isolation::Serializable, |tx| {
                    let mut fx = Effects::default();
                    if maintenance::try_lock(tx.0, maintenance::REAPER_LOCK).await? {
                        let (stats, more) =
                            workflow::leases::reap_batch(tx, &self.rules, &mut fx, now).await?;
                        (stats, fx, more)
                    } else {
                        (ReapStats::default(), fx, false)
                    }
                })
                .await?;
                stats.retried += batch.retried;
                stats.dead += batch.dead;
                effects.absorb(fx);
                if !more {
                    return Ok(Applied {
                        value: stats,
                        effects,
                    });
                }
            }
        })
    }

    fn prune_terminal(&self, finished_before: i64, now: i64) -> StoreFuture<'_, u64> {
        Box::pin(async move {
            let mut pruned = 0;
            loop {
                let (n, more) = in_tx!(self, Isolation::Serializable, |tx| {
                    if maintenance::try_lock(tx.0, maintenance::PRUNE_LOCK).await? {
                        maintenance::prune_terminal_batch(tx.0, finished_before, now).await?
                    } else {
                        (0, false)
                    }
                })
                .await?;
                pruned += n;
                if !more {
                    return Ok(pruned);
                }
            }
        })
    }

    fn compact_log(&self) -> StoreFuture<'_, LogStats> {
        // PostgreSQL manages its own write-ahead log (checkpoints, recycling).
        Box::pin(async move {
            Ok(LogStats {
                complete: true,
                ..LogStats::default()
            })
        })
    }

    fn job_info(&self, job: JobId) -> StoreFuture<'_, Option<JobInfo>> {
        Box::pin(async move { read(reads::job_info(&self.pool, job).await) })
    }

    fn job_counts(&self) -> StoreFuture<'_, Vec<(JobState, u64)>> {
        Box::pin(async move { read(reads::job_counts(&self.pool).await) })
    }

    fn retry_came_due(&self, after: i64, upto: i64) -> StoreFuture<'_, bool> {
        Box::pin(async move { read(reads::retry_came_due(&self.pool, after, upto).await) })
    }

    fn workers(&self, since: i64) -> StoreFuture<'_, Vec<WorkerView>> {
        Box::pin(async move { read(views::workers(&self.pool, since).await) })
    }

    fn announce_jobs(&self) {
        // Full: an announcement is queued already, and covers this one.
        let _ = self.announcements.try_send(());
    }

    fn wake_on_announcements(&self, claimers: std::sync::Arc<tokio::sync::Notify>) {
        let listener = announce::spawn_listener(self.pool.clone(), self.replica.clone(), claimers);
        self.tasks
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(listener);
    }

    fn close(&self) -> StoreFuture<'_, ()> {
        Box::pin(async move {
            PgStore::close(self).await;
            Ok(())
        })
    }

    fn start_simulation(
        &self,
        id: SimulationId,
        req: SimulateRequest,
        now: i64,
    ) -> StoreFuture<'_, bool> {
        Box::pin(async move {
            let (id, req) = (&id, &req);
            let attempts = self.rules.default_max_attempts;
            in_tx!(self, Isolation::Serializable, |tx| {
                workflow::simulation::start(tx, attempts, id, req, now).await?
            })
            .await
        })
    }

    fn simulation(&self, id: SimulationId) -> StoreFuture<'_, Option<Simulation>> {
        Box::pin(async move { read(simulations::simulation(&self.pool, &id).await) })
    }
}

#[cfg(test)]
mod tests {
    use sqlx::Row as _;

    use super::*;

    /// `synchronous_commit` as a transaction opened with `begin` sees it, then as the next
    /// transaction on the same connection does.
    async fn settings(pool: &PgPool, begin: &'static str) -> (String, String) {
        let mut tx = pool.begin_with(begin).await.expect("begin");
        let inside: String = sqlx::query("SHOW synchronous_commit")
            .fetch_one(&mut *tx)
            .await
            .expect("show")
            .get(0);
        tx.commit().await.expect("commit");
        let mut tx = snapshot(pool).await.expect("begin");
        let after: String = sqlx::query("SHOW synchronous_commit")
            .fetch_one(&mut *tx)
            .await
            .expect("show")
            .get(0);
        (inside, after)
    }

    /// A claim's commit skips the flush in its own transaction only: the pooled connection
    /// goes back to flushing commits, so the completion that runs on it next is durable.
    #[tokio::test]
    async fn a_claim_skips_the_flush_and_leaves_the_connection_flushing() {
        let Some(db) = opesel_testkit::postgres::postgres_or_skip() else {
            return;
        };
        // One connection: every transaction below runs on the same session.
        let pool = PgPoolOptions::new()
            .max_connections(1)
            .connect(db.url())
            .await
            .expect("connect");
        let off = ("off".to_owned(), "on".to_owned());
        assert_eq!(settings(&pool, claim_begin(false)).await, off);
        let on = ("on".to_owned(), "on".to_owned());
        assert_eq!(settings(&pool, claim_begin(true)).await, on);
        assert_eq!(settings(&pool, Isolation::Serializable.begin()).await, on);
        pool.close().await;
    }
}
