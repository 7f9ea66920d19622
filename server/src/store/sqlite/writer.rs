//! Group commit: the one thread that owns the write connection.
//!
//! Every write request is a closure over the write connection, queued on a channel. The
//! writer takes the first queued request and everything queued behind it (up to
//! `max_write_batch`, which bounds the latency a batch adds to its first request), and runs
//! them inside ONE `BEGIN IMMEDIATE … COMMIT`, each in its own `SAVEPOINT` so that a request's
//! error rolls back only its own work (a batch of one runs without a savepoint, exactly like a
//! transaction of its own). A request declared [`Atomicity::NothingOnError`] (it fails only
//! before writing anything, e.g. one statement) needs no savepoint and runs without one.
//! Claims are queued as such ([`Writer::claim`]): a batch's claims run first, in one
//! multi-statement query sent with its `BEGIN`.
//!
//! Replies are sent only after the `COMMIT` returned, so a reply still means "committed and
//! fsynced" (`synchronous = FULL`); the fsync is paid once per batch instead of once per
//! request. While a batch is committing, new requests queue up and form the next batch: under
//! load batches grow by themselves, and a lone request is never delayed by a timer. Each
//! statement is a round trip to the connection's thread, which is what a write costs most
//! besides the fsync: hence the fewest statements per request, and control statements that
//! share a round trip.
//!
//! A request queued as background work ([`Writer::write_background`]: a step of planning a big
//! study) never shares a batch: it runs alone, after the batch of what was queued before it,
//! so a heartbeat queued behind a planning step waits for at most that one step, never for
//! the next as well. Background requests run one at a time, in order, one after each batch of
//! other requests, so they are never starved either. A background request's commit does not
//! wait for the fsync (`synchronous = NORMAL` for that one transaction): its reply means
//! committed, durable once the next ordinary commit returns (the log is one file, synced up
//! to its end), which is what its caller waits for before it answers a client. A heartbeat
//! queued behind it then waits for its statements, not for a disk flush as well.
//!
//! Requests in one batch see each other's writes (same connection, same transaction), which
//! is the serial order they ran in. A request never depends on another request of its own
//! batch: its caller only sends it after the reply to anything it depends on, and that reply
//! comes after the commit. So any order of one batch's requests is a valid serial order.

use std::collections::VecDeque;
use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use sqlx::{Connection, SqliteConnection};
use tokio::sync::{mpsc, oneshot, Mutex};

use opesel_protocol::jobs::ClaimedJob;

use super::{claims, StoreSettings};
use crate::metrics::Metrics;
use crate::store::{ClaimParams, StoreError, StoreResult};
use crate::workflow::model::Applied;

/// Requests that may wait for the writer before senders are slowed down.
const QUEUE_DEPTH: usize = 1024;

/// A batch that held the writer this long is logged (warn) with where its time went: every
/// request queued behind it waited as long (the heartbeat p99 bound is 100 ms).
const SLOW_BATCH: std::time::Duration = std::time::Duration::from_millis(100);

/// What every write request may use besides the connection: the scheduling settings and the
/// counters.
pub(crate) struct WriteCtx {
    /// The scheduling rules the workflow applies.
    pub rules: crate::workflow::Rules,
    /// Every setting of the store.
    pub settings: StoreSettings,
    /// Event counters.
    pub metrics: Arc<Metrics>,
    /// Full disk and damaged pages, for readiness.
    pub(crate) health: super::Health,
}

/// The future a write request runs on the write connection.
pub(super) type WriteFuture<'c, T> = Pin<Box<dyn Future<Output = StoreResult<T>> + Send + 'c>>;

/// What the writer may assume about a request that fails, which decides whether it needs a
/// savepoint of its own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Atomicity {
    /// It may fail after some of its statements wrote: it runs in a savepoint, rolled back
    /// when it fails.
    Savepoint,
    /// It returns an error only when it wrote nothing (one statement, which SQLite undoes
    /// by itself when it fails; or reads followed by one such statement). It runs without a
    /// savepoint, which saves a round trip to the connection's thread per request.
    NothingOnError,
}

/// A queued request with its result type erased.
trait QueuedWrite: Send {
    /// Runs the request inside the batch's transaction; true when it succeeded.
    fn run<'c>(
        &'c mut self,
        conn: &'c mut SqliteConnection,
        ctx: &'c WriteCtx,
    ) -> Pin<Box<dyn Future<Output = bool> + Send + 'c>>;
    /// Replies, once the batch's commit (or its failure) is known.
    fn finish(self: Box<Self>, commit: Result<(), &str>);
    /// When the request was queued.
    fn queued_at(&self) -> std::time::Instant;
    /// Whether it needs a savepoint.
    fn atomicity(&self) -> Atomicity;
}

struct Queued<T, F> {
    queued_at: std::time::Instant,
    atomicity: Atomicity,
    op: Option<F>,
    outcome: Option<StoreResult<T>>,
    reply: oneshot::Sender<StoreResult<T>>,
}

impl<T, F> QueuedWrite for Queued<T, F>
where
    T: Send + 'static,
    F: for<'c> FnOnce(&'c mut SqliteConnection, &'c WriteCtx) -> WriteFuture<'c, T>
        + Send
        + 'static,
{
    fn run<'c>(
        &'c mut self,
        conn: &'c mut SqliteConnection,
        ctx: &'c WriteCtx,
    ) -> Pin<Box<dyn Future<Output = bool> + Send + 'c>> {
        Box::pin(async move {
            let Some(op) = self.op.take() else {
                return false;
            };
            let r = op(conn, ctx).await;
            let ok = r.is_ok();
            self.outcome = Some(r);
            ok
        })
    }

    fn finish(self: Box<Self>, commit: Result<(), &str>) {
        reply(self.reply, self.outcome, commit);
    }

    fn queued_at(&self) -> std::time::Instant {
        self.queued_at
    }

    fn atomicity(&self) -> Atomicity {
        self.atomicity
    }
}

enum Msg {
    Write(Box<dyn QueuedWrite>),
    Background(Box<dyn QueuedWrite>),
    Claim(Box<QueuedClaim>),
    Close(oneshot::Sender<()>),
}

/// A queued claim. Claims are the one request the writer knows by name: all the claims of a
/// batch run first, as one multi-statement query sent with the batch's `BEGIN IMMEDIATE`
/// (`claims::claim_batch`), which saves a round trip to the connection's thread per claim.
/// Running them ahead of the batch's other requests is a valid serial order: requests in one
/// batch were all in flight at once, and none depends on another (see the module docs).
struct QueuedClaim {
    queued_at: std::time::Instant,
    params: ClaimParams,
    now: i64,
    outcome: Option<StoreResult<Applied<Option<ClaimedJob>>>>,
    reply: oneshot::Sender<StoreResult<Applied<Option<ClaimedJob>>>>,
}

impl QueuedClaim {
    fn finish(self, commit: Result<(), &str>) {
        reply(self.reply, self.outcome, commit);
    }
}

/// Answers a request once its batch's commit (or its failure) is known.
fn reply<T>(
    to: oneshot::Sender<StoreResult<T>>,
    outcome: Option<StoreResult<T>>,
    commit: Result<(), &str>,
) {
    let out = match (outcome, commit) {
        (Some(Ok(v)), Ok(())) => Ok(v),
        // Its own error stands; its work was rolled back either way.
        (Some(Err(e)), _) => Err(e),
        (Some(Ok(_)) | None, Err(m)) => Err(StoreError::Commit(m.to_owned())),
        (None, Ok(())) => Err(StoreError::Commit("request was not run".into())),
    };
    // The caller may have gone away (client disconnected); the write stands regardless.
    let _ = to.send(out);
}

/// The requests of one write transaction.
#[derive(Default)]
struct Batch {
    claims: Vec<QueuedClaim>,
    writes: Vec<Box<dyn QueuedWrite>>,
    /// A background request's batch (one write): committed without waiting for the fsync.
    unsynced: bool,
}

impl Batch {
    fn len(&self) -> usize {
        self.claims.len() + self.writes.len()
    }

    /// Adds `msg` to the batch (a background request to `background`); the reply channel
    /// of a close request.
    fn push(
        &mut self,
        msg: Msg,
        background: &mut VecDeque<Box<dyn QueuedWrite>>,
    ) -> Option<oneshot::Sender<()>> {
        match msg {
            Msg::Write(w) => self.writes.push(w),
            Msg::Background(w) => background.push_back(w),
            Msg::Claim(c) => self.claims.push(*c),
            Msg::Close(done) => return Some(done),
        }
        None
    }
}

/// Handle to the writer task.
pub(super) struct Writer {
    tx: mpsc::Sender<Msg>,
    /// Signalled when the writer has closed its connection and stopped.
    stopped: Mutex<Option<oneshot::Receiver<()>>>,
}

impl Writer {
    /// Starts the writer on an open connection, on a thread of its own.
    ///
    /// The writer is the serial stage every write goes through, and each statement is a
    /// round trip to the connection's thread. On the shared runtime each of those wake-ups
    /// waited behind HTTP tasks in the workers' run queues; on its own thread (a
    /// single-threaded runtime) the writer is woken by the OS at once, and the HTTP side keeps
    /// the shared runtime's threads.
    pub(super) fn spawn(conn: SqliteConnection, ctx: Arc<WriteCtx>) -> std::io::Result<Writer> {
        let (tx, rx) = mpsc::channel(QUEUE_DEPTH);
        let (stopped_tx, stopped) = oneshot::channel();
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        std::thread::Builder::new()
            .name("opesel-writer".into())
            .spawn(move || {
                runtime.block_on(run(conn, ctx, rx));
                let _ = stopped_tx.send(());
            })?;
        Ok(Writer {
            tx,
            stopped: Mutex::new(Some(stopped)),
        })
    }

    /// Queues `op` and waits until the batch it ran in has committed.
    pub(super) async fn write<T, F>(&self, atomicity: Atomicity, op: F) -> StoreResult<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut SqliteConnection, &'c WriteCtx) -> WriteFuture<'c, T>
            + Send
            + 'static,
    {
        let (reply, rx) = oneshot::channel();
        let q = Queued {
            queued_at: std::time::Instant::now(),
            atomicity,
            op: Some(op),
            outcome: None,
            reply,
        };
        self.submit(Msg::Write(Box::new(q)), rx).await
    }

    /// [`Writer::write`] for background work: it runs in a batch of its own, after the
    /// requests queued before it (see the module docs).
    pub(super) async fn write_background<T, F>(&self, atomicity: Atomicity, op: F) -> StoreResult<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut SqliteConnection, &'c WriteCtx) -> WriteFuture<'c, T>
            + Send
            + 'static,
    {
        let (reply, rx) = oneshot::channel();
        let q = Queued {
            queued_at: std::time::Instant::now(),
            atomicity,
            op: Some(op),
            outcome: None,
            reply,
        };
        self.submit(Msg::Background(Box::new(q)), rx).await
    }

    /// Queues a claim at time `now` and waits until the batch it ran in has committed.
    pub(super) async fn claim(
        &self,
        params: ClaimParams,
        now: i64,
    ) -> StoreResult<Applied<Option<ClaimedJob>>> {
        let (reply, rx) = oneshot::channel();
        let q = QueuedClaim {
            queued_at: std::time::Instant::now(),
            params,
            now,
            outcome: None,
            reply,
        };
        self.submit(Msg::Claim(Box::new(q)), rx).await
    }

    /// Queues `msg` and waits for its reply on `rx`.
    async fn submit<T>(&self, msg: Msg, rx: oneshot::Receiver<StoreResult<T>>) -> StoreResult<T> {
        self.tx
            .send(msg)
            .await
            .map_err(|_| StoreError::Commit("the writer has stopped".into()))?;
        rx.await
            .map_err(|_| StoreError::Commit("the writer stopped before replying".into()))?
    }

    /// Lets queued requests finish, then closes the connection (checkpointing the WAL).
    pub(super) async fn close(&self) {
        let (done, rx) = oneshot::channel();
        if self.tx.send(Msg::Close(done)).await.is_ok() {
            let _ = rx.await;
        }
        if let Some(stopped) = self.stopped.lock().await.take() {
            let _ = stopped.await;
        }
    }
}

async fn run(mut conn: SqliteConnection, ctx: Arc<WriteCtx>, mut rx: mpsc::Receiver<Msg>) {
    let max_batch = ctx.settings.max_write_batch.max(1);
    let mut batch = Batch::default();
    let mut background = VecDeque::new();
    let mut closing = None;
    while closing.is_none() {
        if background.is_empty() {
            match rx.recv().await {
                Some(msg) => closing = batch.push(msg, &mut background),
                None => break,
            }
        }
        while closing.is_none() && batch.len() < max_batch {
            match rx.try_recv() {
                Ok(msg) => closing = batch.push(msg, &mut background),
                Err(_) => break,
            }
        }
        if batch.len() > 0 {
            run_batch(&mut conn, &ctx, &mut batch).await;
        }
        // Then one background request, alone.
        if let Some(w) = background.pop_front() {
            batch.writes.push(w);
            batch.unsynced = true;
            run_batch(&mut conn, &ctx, &mut batch).await;
        }
    }
    // Closing: what is queued in the background still runs, as before a close.
    while let Some(w) = background.pop_front() {
        batch.writes.push(w);
        batch.unsynced = true;
        run_batch(&mut conn, &ctx, &mut batch).await;
    }
    let _ = conn.close().await;
    if let Some(done) = closing {
        let _ = done.send(());
    }
}

/// Runs one batch and replies to each of its requests.
async fn run_batch(conn: &mut SqliteConnection, ctx: &WriteCtx, batch: &mut Batch) {
    let started = std::time::Instant::now();
    let queued = batch
        .claims
        .iter()
        .map(|c| c.queued_at)
        .chain(batch.writes.iter().map(|w| w.queued_at()));
    for at in queued {
        ctx.metrics
            .write_queue_wait
            .observe(started.saturating_duration_since(at));
    }
    let oldest = batch
        .claims
        .iter()
        .map(|c| c.queued_at)
        .chain(batch.writes.iter().map(|w| w.queued_at()))
        .min()
        .map(|at| started.saturating_duration_since(at))
        .unwrap_or_default();
    let mut commit_took = std::time::Duration::ZERO;
    let result = execute(conn, ctx, batch, &mut commit_took).await;
    let took = started.elapsed();
    ctx.metrics.write_transaction.observe(took);
    if took >= SLOW_BATCH / 5 {
        let (claims, writes) = (batch.claims.len(), batch.writes.len());
        let (run_ms, commit_ms) = (
            (took - commit_took).as_secs_f64() * 1e3,
            commit_took.as_secs_f64() * 1e3,
        );
        let waited_ms = oldest.as_secs_f64() * 1e3;
        if took >= SLOW_BATCH {
            tracing::warn!(
                claims,
                writes,
                run_ms,
                commit_ms,
                waited_ms,
                "slow write batch"
            );
        } else {
            tracing::debug!(
                claims,
                writes,
                run_ms,
                commit_ms,
                waited_ms,
                "slow write batch"
            );
        }
    }
    let commit = match &result {
        Ok(()) => {
            Metrics::add(&ctx.metrics.write_batches, 1);
            Metrics::add(&ctx.metrics.write_batch_requests, batch.len() as u64);
            Ok(())
        }
        Err(e) => {
            if super::errors::is_busy(e) {
                Metrics::add(&ctx.metrics.sqlite_busy, 1);
            }
            tracing::error!(error = %e, requests = batch.len(), "write batch failed");
            // Possibly already rolled back by SQLite itself; then this fails harmlessly.
            let _ = run_control(conn, "ROLLBACK").await;
            Err(e.to_string())
        }
    };
    let commit = commit.as_ref().map(|_| ()).map_err(|m| m.as_str());
    for c in batch.claims.drain(..) {
        c.finish(commit);
    }
    for w in batch.writes.drain(..) {
        w.finish(commit);
    }
    batch.unsynced = false;
}

/// `BEGIN IMMEDIATE` together with the batch's claims, then each other request in its
/// savepoint (when it needs one), `COMMIT`. Adjacent control statements share one round trip
/// to the connection's thread: they wait in `control` until the next request that needs a
/// savepoint, or the COMMIT. (Boxed with explicit lifetimes: the spawned task must be `Send`
/// for every borrow of the connection.)
fn execute<'c>(
    conn: &'c mut SqliteConnection,
    ctx: &'c WriteCtx,
    batch: &'c mut Batch,
    commit_took: &'c mut std::time::Duration,
) -> Pin<Box<dyn Future<Output = StoreResult<()>> + Send + 'c>> {
    Box::pin(async move {
        // BEGIN IMMEDIATE takes the write lock up front: no read-then-write inside the batch
        // can fail with a deferred-upgrade SQLITE_BUSY, and what a request read stays true
        // until the commit (this connection is the only writer).
        let mut begun = false;
        if !batch.claims.is_empty() {
            let claims: Vec<(&ClaimParams, i64)> =
                batch.claims.iter().map(|c| (&c.params, c.now)).collect();
            // A claim fails only before it wrote (see claims::claim_batch), so claims need no
            // savepoints; an Err here is the query's, and fails the batch.
            let outcomes =
                claims::claim_batch(&ctx.rules, conn, "BEGIN IMMEDIATE", &claims).await?;
            for (c, outcome) in batch.claims.iter_mut().zip(outcomes) {
                c.outcome = Some(outcome);
            }
            begun = true;
        }
        if let ([single], false) = (batch.writes.as_mut_slice(), begun) {
            if batch.unsynced {
                // Set outside the transaction, and set back whatever the outcome.
                run_control(conn, "PRAGMA synchronous = NORMAL").await?;
                let r = async {
                    run_control(conn, "BEGIN IMMEDIATE").await?;
                    let ok = single.run(conn, ctx).await;
                    end(
                        conn,
                        ctx,
                        if ok { "COMMIT" } else { "ROLLBACK" },
                        commit_took,
                    )
                    .await
                }
                .await;
                let reset = run_control(conn, "PRAGMA synchronous = FULL").await;
                return r.and(reset);
            }
            run_control(conn, "BEGIN IMMEDIATE").await?;
            let ok = single.run(conn, ctx).await;
            return end(
                conn,
                ctx,
                if ok { "COMMIT" } else { "ROLLBACK" },
                commit_took,
            )
            .await;
        }
        let mut control = String::from(if begun { "" } else { "BEGIN IMMEDIATE" });
        // Whether `control` must run before the next request: BEGIN and ROLLBACK TO must
        // (the rollback must not undo the next request's writes), a bare RELEASE need not (a
        // request without a savepoint that fails wrote nothing, so running it inside the
        // previous request's released-to-be savepoint changes nothing).
        let mut must_run = !begun;
        for w in batch.writes.iter_mut() {
            let savepoint = w.atomicity() == Atomicity::Savepoint;
            if savepoint {
                if !control.is_empty() {
                    control.push_str("; ");
                }
                control.push_str("SAVEPOINT request");
            }
            if savepoint || must_run {
                run_control(conn, &control).await?;
                control.clear();
                must_run = false;
            }
            let ok = w.run(conn, ctx).await;
            if savepoint {
                if !control.is_empty() {
                    control.push_str("; ");
                }
                if ok {
                    control.push_str("RELEASE request");
                } else {
                    control.push_str("ROLLBACK TO request; RELEASE request");
                    must_run = true;
                }
            }
        }
        if !control.is_empty() {
            control.push_str("; ");
        }
        control.push_str("COMMIT");
        end(conn, ctx, &control, commit_took).await
    })
}

/// Runs the control statements that end the transaction, timing them (the fsync, and an
/// automatic checkpoint when the commit triggers one) into `took`.
async fn end(
    conn: &mut SqliteConnection,
    ctx: &WriteCtx,
    sql: &str,
    took: &mut std::time::Duration,
) -> StoreResult<()> {
    let started = std::time::Instant::now();
    let r = run_control(conn, sql).await;
    *took = started.elapsed();
    ctx.metrics.write_commit.observe(*took);
    r
}

/// Runs transaction-control statements.
fn run_control<'c>(
    conn: &'c mut SqliteConnection,
    sql: &'c str,
) -> Pin<Box<dyn Future<Output = StoreResult<()>> + Send + 'c>> {
    Box::pin(async move {
        // sqlx's SQLite driver runs every statement of the string, in order.
        sqlx::query(sql).execute(conn).await?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqliteSynchronous};
    use sqlx::{ConnectOptions, Row};

    use super::*;
    use crate::config::Backoff;

    async fn writer(dir: &std::path::Path) -> (Writer, Arc<WriteCtx>, SqliteConnectOptions) {
        let opts = SqliteConnectOptions::new()
            .filename(dir.join("w.db"))
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full);
        let mut conn = opts.connect().await.unwrap();
        sqlx::query("CREATE TABLE t (id INTEGER PRIMARY KEY, v TEXT NOT NULL)")
            .execute(&mut conn)
            .await
            .unwrap();
        let settings = StoreSettings {
            lease_ttl_ms: 1_000,
            heartbeat_interval_ms: 250,
            default_max_attempts: 3,
            max_lease_expiries: 10,
            backoff: Backoff::default(),
            retry_elsewhere_ms: 2_000,
            max_write_batch: 64,
            wal_size_limit_bytes: 1 << 20,
            max_db_pages: None,
            skip_quick_check: false,
            one_step_scores: true,
        };
        let ctx = Arc::new(WriteCtx {
            rules: settings.rules(),
            settings,
            metrics: Arc::new(Metrics::default()),
            health: Default::default(),
        });
        (
            Writer::spawn(conn, ctx.clone()).expect("writer thread"),
            ctx,
            opts,
        )
    }

    /// Inserts row `id`, then fails when `fail` is set (after writing, so only the savepoint
    /// rollback can undo it).
    async fn insert(conn: &mut SqliteConnection, id: i64, fail: bool) -> StoreResult<i64> {
        sqlx::query("INSERT INTO t (id, v) VALUES (?1, 'x')")
            .bind(id)
            .execute(&mut *conn)
            .await?;
        if fail {
            return Err(StoreError::invalid("id", format!("{id} is refused")));
        }
        Ok(id)
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_failing_request_rolls_back_alone_and_replies_follow_the_commit() {
        let dir = tempfile::tempdir().unwrap();
        let (w, ctx, opts) = writer(dir.path()).await;
        let w = Arc::new(w);
        // A first request holds the writer until released, so the next ones all queue up and
        // must be committed together in one batch.
        let (started, is_running) = oneshot::channel::<()>();
        let (release, hold) = oneshot::channel::<()>();
        let first = {
            let w = w.clone();
            tokio::spawn(async move {
                w.write(Atomicity::Savepoint, move |conn, _| {
                    Box::pin(async move {
                        let _ = started.send(());
                        let _ = hold.await;
                        insert(conn, 0, false).await
                    })
                })
                .await
            })
        };
        is_running.await.unwrap();
        // Every mix of neighbours: by id % 4, a request with a savepoint that succeeds (1) or
        // fails after writing (2), and one without that succeeds (0) or fails writing
        // nothing (3: its insert hits the primary key of row 0).
        const QUEUED: i64 = 12;
        let mut queued = Vec::new();
        for id in 1..=QUEUED {
            let writer = w.clone();
            queued.push(tokio::spawn(async move {
                let w = writer;
                match id % 4 {
                    1 | 2 => {
                        w.write(Atomicity::Savepoint, move |conn, _| {
                            Box::pin(insert(conn, id, id % 4 == 2))
                        })
                        .await
                    }
                    0 => {
                        w.write(Atomicity::NothingOnError, move |conn, _| {
                            Box::pin(insert(conn, id, false))
                        })
                        .await
                    }
                    _ => {
                        w.write(Atomicity::NothingOnError, move |conn, _| {
                            Box::pin(insert(conn, 0, false))
                        })
                        .await
                    }
                }
            }));
            // Queued one after the other, so the batch runs them in id order.
            while w.tx.max_capacity() - w.tx.capacity() < id as usize {
                tokio::task::yield_now().await;
            }
        }
        release.send(()).unwrap();
        assert_eq!(first.await.unwrap().unwrap(), 0);
        let mut reader = opts.read_only(true).connect().await.unwrap();
        for (i, t) in queued.into_iter().enumerate() {
            let id = i as i64 + 1;
            let r = t.await.unwrap();
            // Once the reply is in, another connection sees the committed row (or its absence).
            let seen = sqlx::query("SELECT COUNT(*) AS n FROM t WHERE id = ?1")
                .bind(id)
                .fetch_one(&mut reader)
                .await
                .unwrap()
                .get::<i64, _>("n");
            match id % 4 {
                2 => {
                    assert!(matches!(r, Err(StoreError::Invalid { .. })), "{r:?}");
                    assert_eq!(seen, 0, "the failed request's insert was rolled back");
                }
                3 => {
                    assert!(matches!(r, Err(StoreError::Database(_))), "{r:?}");
                    assert_eq!(seen, 0);
                }
                _ => {
                    assert_eq!(r.unwrap(), id);
                    assert_eq!(seen, 1, "row {id} is committed when its reply arrives");
                }
            }
        }
        let n: i64 = sqlx::query("SELECT COUNT(*) AS n FROM t")
            .fetch_one(&mut reader)
            .await
            .unwrap()
            .get("n");
        assert_eq!(n, 1 + 6, "row 0 and the six successful requests' rows");
        let batches = ctx
            .metrics
            .write_batches
            .load(std::sync::atomic::Ordering::Relaxed);
        let requests = ctx
            .metrics
            .write_batch_requests
            .load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(requests, 1 + QUEUED as u64);
        assert_eq!(batches, 2, "the queued requests shared one commit");
        w.close().await;
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn background_work_runs_alone_after_what_was_queued_before_it() {
        let dir = tempfile::tempdir().unwrap();
        let (w, ctx, _opts) = writer(dir.path()).await;
        let w = Arc::new(w);
        // A first request holds the writer while a background request and then two ordinary
        // ones queue up behind it.
        let (started, is_running) = oneshot::channel::<()>();
        let (release, hold) = oneshot::channel::<()>();
        let first = {
            let w = w.clone();
            tokio::spawn(async move {
                w.write(Atomicity::Savepoint, move |conn, _| {
                    Box::pin(async move {
                        let _ = started.send(());
                        let _ = hold.await;
                        insert(conn, 0, false).await
                    })
                })
                .await
            })
        };
        is_running.await.unwrap();
        let queued = |w: &Arc<Writer>, n: usize| {
            let w = w.clone();
            async move {
                while w.tx.max_capacity() - w.tx.capacity() < n {
                    tokio::task::yield_now().await;
                }
            }
        };
        // Each request records the rows it saw and the connection's synchronous setting.
        async fn seen(conn: &mut SqliteConnection, id: i64) -> StoreResult<(i64, i64)> {
            insert(conn, id, false).await?;
            let rows: i64 = sqlx::query("SELECT COUNT(*) AS n FROM t")
                .fetch_one(&mut *conn)
                .await?
                .get("n");
            let sync: i64 = sqlx::query("PRAGMA synchronous")
                .fetch_one(&mut *conn)
                .await?
                .get(0);
            Ok((rows, sync))
        }
        let background = {
            let w = w.clone();
            tokio::spawn(async move {
                w.write_background(Atomicity::Savepoint, |conn, _| Box::pin(seen(conn, 1)))
                    .await
            })
        };
        queued(&w, 1).await;
        let mut ordinary = Vec::new();
        for id in [2, 3] {
            let w2 = w.clone();
            ordinary.push(tokio::spawn(async move {
                w2.write(Atomicity::Savepoint, move |conn, _| {
                    Box::pin(seen(conn, id))
                })
                .await
            }));
            queued(&w, id as usize).await;
        }
        release.send(()).unwrap();
        first.await.unwrap().unwrap();
        // The two ordinary requests, queued after the background one, ran first, in one batch
        // (each saw row 0 and both their rows at most), fsynced (FULL = 2); the background one
        // ran alone after them, without the fsync (NORMAL = 1).
        for t in ordinary {
            let (rows, sync) = t.await.unwrap().unwrap();
            assert!(
                rows <= 3,
                "an ordinary request ran after the background one: {rows}"
            );
            assert_eq!(sync, 2);
        }
        assert_eq!(background.await.unwrap().unwrap(), (4, 1));
        // The setting is back for what follows.
        let (_, sync) = w
            .write(Atomicity::Savepoint, |conn, _| Box::pin(seen(conn, 4)))
            .await
            .unwrap();
        assert_eq!(sync, 2);
        let batches = ctx
            .metrics
            .write_batches
            .load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(
            batches, 4,
            "the first, the ordinary two, the background one, the last"
        );
        w.close().await;
    }

    #[tokio::test]
    async fn a_batch_that_cannot_commit_fails_every_request_in_it() {
        let dir = tempfile::tempdir().unwrap();
        let (w, _ctx, opts) = writer(dir.path()).await;
        // A request that ends the transaction itself makes the batch's COMMIT fail; its
        // successful neighbour must then get an error too, not a false acknowledgement.
        let (a, b) = tokio::join!(
            w.write(Atomicity::Savepoint, |conn, _| Box::pin(insert(
                conn, 1, false
            ))),
            w.write(Atomicity::Savepoint, |conn, _| Box::pin(async move {
                sqlx::query("ROLLBACK").execute(&mut *conn).await?;
                Ok(())
            })),
        );
        // Depending on how the two were batched, the first either committed alone or shared
        // the broken batch; an acknowledged row must exist, an unacknowledged one must not.
        let mut reader = opts.read_only(true).connect().await.unwrap();
        let n: i64 = sqlx::query("SELECT COUNT(*) AS n FROM t WHERE id = 1")
            .fetch_one(&mut reader)
            .await
            .unwrap()
            .get("n");
        assert_eq!(a.is_ok(), n == 1, "{a:?}");
        assert!(b.is_err());
        // The writer is still usable afterwards.
        assert_eq!(
            w.write(Atomicity::Savepoint, |conn, _| Box::pin(insert(
                conn, 2, false
            )))
            .await
            .unwrap(),
            2
        );
        w.close().await;
    }
}
