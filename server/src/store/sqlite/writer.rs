//! Group commit: the one task that owns the write connection.
//!
//! Every write request is a closure over the write connection, queued on a channel. The
//! writer takes the first queued request and everything queued behind it (up to
//! `max_write_batch`, which bounds the latency a batch adds to its first request), and runs them in order inside ONE `BEGIN IMMEDIATE … COMMIT`, each in its
//! own `SAVEPOINT` so that a request's error rolls back only its own work (a batch of one runs
//! without a savepoint, exactly like a transaction of its own). Replies are sent
//! only after the `COMMIT` returned, so a reply still means "committed and fsynced"
//! (`synchronous = FULL`); the fsync, which dominates a small write transaction, is paid once
//! per batch instead of once per request. While a batch is committing, new requests queue up
//! and form the next batch: under load batches grow by themselves, and a lone request is
//! never delayed by a timer.
//!
//! Requests in one batch see each other's writes (same connection, same transaction), which
//! is the serial order they ran in. A request never depends on another request of its own
//! batch: its caller only sends it after the reply to anything it depends on, and that reply
//! comes after the commit.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;

use sqlx::{Connection, SqliteConnection};
use tokio::sync::{mpsc, oneshot, Mutex};

use super::StoreSettings;
use crate::metrics::Metrics;
use crate::store::{StoreError, StoreResult};

/// Requests that may wait for the writer before senders are slowed down.
const QUEUE_DEPTH: usize = 1024;

/// What every write request may use besides the connection: the scheduling settings and the
/// counters.
pub(crate) struct WriteCtx {
    /// Lease, heartbeat, attempt and retry settings.
    pub settings: StoreSettings,
    /// Event counters.
    pub metrics: Arc<Metrics>,
}

/// The future a write request runs on the write connection.
pub(super) type WriteFuture<'c, T> = Pin<Box<dyn Future<Output = StoreResult<T>> + Send + 'c>>;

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
}

struct Queued<T, F> {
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
        let out = match (self.outcome, commit) {
            (Some(Ok(v)), Ok(())) => Ok(v),
            // Its own error stands; its work was rolled back either way.
            (Some(Err(e)), _) => Err(e),
            (Some(Ok(_)) | None, Err(m)) => Err(StoreError::Commit(m.to_owned())),
            (None, Ok(())) => Err(StoreError::Commit("request was not run".into())),
        };
        // The caller may have gone away (client disconnected); the write stands regardless.
        let _ = self.reply.send(out);
    }
}

enum Msg {
    Write(Box<dyn QueuedWrite>),
    Close(oneshot::Sender<()>),
}

/// Handle to the writer task.
pub(super) struct Writer {
    tx: mpsc::Sender<Msg>,
    task: Mutex<Option<tokio::task::JoinHandle<()>>>,
}

impl Writer {
    /// Starts the writer task on an open connection.
    pub(super) fn spawn(conn: SqliteConnection, ctx: Arc<WriteCtx>) -> Writer {
        let (tx, rx) = mpsc::channel(QUEUE_DEPTH);
        let task = tokio::spawn(run(conn, ctx, rx));
        Writer {
            tx,
            task: Mutex::new(Some(task)),
        }
    }

    /// Queues `op` and waits until the batch it ran in has committed.
    pub(super) async fn write<T, F>(&self, op: F) -> StoreResult<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut SqliteConnection, &'c WriteCtx) -> WriteFuture<'c, T>
            + Send
            + 'static,
    {
        let (reply, rx) = oneshot::channel();
        let q = Queued {
            op: Some(op),
            outcome: None,
            reply,
        };
        self.tx
            .send(Msg::Write(Box::new(q)))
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
        if let Some(task) = self.task.lock().await.take() {
            let _ = task.await;
        }
    }
}

async fn run(mut conn: SqliteConnection, ctx: Arc<WriteCtx>, mut rx: mpsc::Receiver<Msg>) {
    let max_batch = ctx.settings.max_write_batch.max(1);
    let mut batch: Vec<Box<dyn QueuedWrite>> = Vec::with_capacity(max_batch);
    let mut closing = None;
    while closing.is_none() {
        match rx.recv().await {
            Some(Msg::Write(w)) => batch.push(w),
            Some(Msg::Close(done)) => closing = Some(done),
            None => break,
        }
        while closing.is_none() && batch.len() < max_batch {
            match rx.try_recv() {
                Ok(Msg::Write(w)) => batch.push(w),
                Ok(Msg::Close(done)) => closing = Some(done),
                Err(_) => break,
            }
        }
        if !batch.is_empty() {
            run_batch(&mut conn, &ctx, &mut batch).await;
        }
    }
    let _ = conn.close().await;
    if let Some(done) = closing {
        let _ = done.send(());
    }
}

/// Runs one batch and replies to each of its requests.
async fn run_batch(
    conn: &mut SqliteConnection,
    ctx: &WriteCtx,
    batch: &mut Vec<Box<dyn QueuedWrite>>,
) {
    let started = std::time::Instant::now();
    let result = execute(conn, ctx, batch).await;
    ctx.metrics.write_transaction.observe(started.elapsed());
    let commit = match &result {
        Ok(()) => {
            Metrics::add(&ctx.metrics.write_batches, 1);
            Metrics::add(&ctx.metrics.write_batch_requests, batch.len() as u64);
            Ok(())
        }
        Err(e) => {
            if e.is_busy() {
                Metrics::add(&ctx.metrics.sqlite_busy, 1);
            }
            tracing::error!(error = %e, requests = batch.len(), "write batch failed");
            // Possibly already rolled back by SQLite itself; then this fails harmlessly.
            let _ = control(conn, "ROLLBACK").await;
            Err(e.to_string())
        }
    };
    for w in batch.drain(..) {
        w.finish(commit.as_ref().map(|_| ()).map_err(|m| m.as_str()));
    }
}

/// `BEGIN IMMEDIATE`, each request in its savepoint, `COMMIT`. Adjacent control statements
/// share one round trip to the connection's thread. (Boxed with explicit lifetimes: the
/// spawned task must be `Send` for every borrow of the connection.)
fn execute<'c>(
    conn: &'c mut SqliteConnection,
    ctx: &'c WriteCtx,
    batch: &'c mut [Box<dyn QueuedWrite>],
) -> Pin<Box<dyn Future<Output = StoreResult<()>> + Send + 'c>> {
    Box::pin(async move {
        // BEGIN IMMEDIATE takes the write lock up front: no read-then-write inside the batch
        // can fail with a deferred-upgrade SQLITE_BUSY, and what a request read stays true
        // until the commit (this connection is the only writer).
        if let [single] = batch {
            control(conn, "BEGIN IMMEDIATE").await?;
            let ok = single.run(conn, ctx).await;
            return control(conn, if ok { "COMMIT" } else { "ROLLBACK" }).await;
        }
        control(conn, "BEGIN IMMEDIATE; SAVEPOINT request").await?;
        let n = batch.len();
        for (i, w) in batch.iter_mut().enumerate() {
            let ok = w.run(conn, ctx).await;
            let last = i + 1 == n;
            let sql = match (ok, last) {
                (true, false) => "RELEASE request; SAVEPOINT request",
                (true, true) => "RELEASE request; COMMIT",
                (false, false) => "ROLLBACK TO request; RELEASE request; SAVEPOINT request",
                (false, true) => "ROLLBACK TO request; RELEASE request; COMMIT",
            };
            control(conn, sql).await?;
        }
        Ok(())
    })
}

/// Runs transaction-control statements.
fn control<'c>(
    conn: &'c mut SqliteConnection,
    sql: &'static str,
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
        let ctx = Arc::new(WriteCtx {
            settings: StoreSettings {
                lease_ttl_ms: 1_000,
                heartbeat_interval_ms: 250,
                default_max_attempts: 3,
                backoff: Backoff::default(),
                max_write_batch: 64,
                wal_size_limit_bytes: 1 << 20,
            },
            metrics: Arc::new(Metrics::default()),
        });
        (Writer::spawn(conn, ctx.clone()), ctx, opts)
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
                w.write(move |conn, _| {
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
        let mut queued = Vec::new();
        for id in 1..=10i64 {
            let w = w.clone();
            queued.push(tokio::spawn(async move {
                w.write(move |conn, _| Box::pin(insert(conn, id, id % 3 == 0)))
                    .await
            }));
        }
        while w.tx.max_capacity() - w.tx.capacity() < 10 {
            tokio::task::yield_now().await;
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
            if id % 3 == 0 {
                assert!(matches!(r, Err(StoreError::Invalid { .. })), "{r:?}");
                assert_eq!(seen, 0, "the failed request's insert was rolled back");
            } else {
                assert_eq!(r.unwrap(), id);
                assert_eq!(seen, 1, "row {id} is committed when its reply arrives");
            }
        }
        let batches = ctx
            .metrics
            .write_batches
            .load(std::sync::atomic::Ordering::Relaxed);
        let requests = ctx
            .metrics
            .write_batch_requests
            .load(std::sync::atomic::Ordering::Relaxed);
        assert_eq!(requests, 11);
        assert_eq!(batches, 2, "the ten queued requests shared one commit");
        w.close().await;
    }

    #[tokio::test]
    async fn a_batch_that_cannot_commit_fails_every_request_in_it() {
        let dir = tempfile::tempdir().unwrap();
        let (w, _ctx, opts) = writer(dir.path()).await;
        // A request that ends the transaction itself makes the batch's COMMIT fail; its
        // successful neighbour must then get an error too, not a false acknowledgement.
        let (a, b) = tokio::join!(
            w.write(|conn, _| Box::pin(insert(conn, 1, false))),
            w.write(|conn, _| Box::pin(async move {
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
            w.write(|conn, _| Box::pin(insert(conn, 2, false)))
                .await
                .unwrap(),
            2
        );
        w.close().await;
    }
}
