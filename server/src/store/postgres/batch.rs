//! Group commit on PostgreSQL: concurrent claims share one transaction, and so do concurrent
//! completions, so one durable `COMMIT` (one WAL flush) and one `BEGIN` serve many requests.
//!
//! Every request of a coordinator used to be a transaction of its own: two flushed commits per
//! job (its claim, its completion) and two extra round trips each. A [`Batcher`]'s runner is a
//! task that takes the first queued request and everything queued behind it (up to
//! `max_batch`), runs them one after the other in ONE transaction at its isolation level, and
//! replies to all after the `COMMIT` returned (how many runners, and why one, is said where
//! the store starts them). While a batch runs, new requests queue up and
//! form the next one: under load batches grow by themselves, and a lone request is never
//! delayed by a timer (as the SQLite writer does).
//!
//! The guarantees are those of the request run alone:
//! - A reply is sent only after the commit of the transaction that holds the request's work,
//!   so an acknowledged completion is durable (`synchronous_commit = on`); a claim's commit is
//!   not flushed unless configured so (the store's doc says why no acknowledged completion
//!   depends on it).
//! - The requests of one batch run in one serial order on one connection, each seeing the
//!   previous ones' writes; none depends on another of its batch (its caller only sends it
//!   after the reply to anything it depends on, which follows the commit), so that order is
//!   a valid serial order. Claims keep `FOR UPDATE SKIP LOCKED` at READ COMMITTED (two claims
//!   of a batch see each other's lease; claims on other replicas skip the rows), completions
//!   run at SERIALIZABLE as they do alone.
//! - All or nothing: when any request of a batch fails (its own refusal such as a fenced
//!   lease, a serialization failure against another replica, a claim that would bury a job,
//!   a failed `COMMIT`), the batch is rolled back and every request in it is answered
//!   [`Batched::Alone`]: its caller runs it again as a transaction of its own, the path that
//!   retries conflicts and says what went wrong. Nothing is counted for a rolled-back batch
//!   (effects are recorded by the caller after the commit that took). A commit whose outcome
//!   is unknown (the connection lost during `COMMIT`) is also run again alone: a completion
//!   is idempotent (the replay returns the first response), and a claim's lease that
//!   committed unseen expires and its job is retried by the reaper, as when a reply is lost.

use std::future::Future;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use sqlx::pool::PoolConnection;
use sqlx::postgres::PgPool;
use sqlx::{Connection as _, PgConnection, Postgres};
use tokio::sync::{mpsc, oneshot, Mutex};
use tokio::task::JoinHandle;

use crate::metrics::Metrics;
use crate::store::StoreResult;
use crate::workflow::Rules;

/// Requests that may wait for a batcher before senders are slowed down.
const QUEUE_DEPTH: usize = 1024;

/// The future a batched request runs on the batch's connection.
pub(super) type BatchFuture<'c, T> = Pin<Box<dyn Future<Output = StoreResult<T>> + Send + 'c>>;

/// What became of a batched request.
#[derive(Debug)]
pub(super) enum Batched<T> {
    /// It ran in a batch that committed.
    Done(T),
    /// It did not take effect: its caller runs it as a transaction of its own.
    Alone,
}

/// A queued request with its result type erased.
trait Queued: Send {
    /// Runs the request inside the batch's transaction; true when it succeeded.
    fn run<'c>(
        &'c mut self,
        conn: &'c mut PgConnection,
        rules: &'c Rules,
    ) -> Pin<Box<dyn Future<Output = bool> + Send + 'c>>;
    /// Replies, once whether the batch committed is known.
    fn finish(self: Box<Self>, committed: bool);
    /// When the request was queued.
    fn queued_at(&self) -> Instant;
}

struct Request<T, F> {
    queued_at: Instant,
    op: Option<F>,
    outcome: Option<T>,
    reply: oneshot::Sender<Batched<T>>,
}

impl<T, F> Queued for Request<T, F>
where
    T: Send + 'static,
    F: for<'c> FnOnce(&'c mut PgConnection, &'c Rules) -> BatchFuture<'c, T> + Send + 'static,
{
    fn run<'c>(
        &'c mut self,
        conn: &'c mut PgConnection,
        rules: &'c Rules,
    ) -> Pin<Box<dyn Future<Output = bool> + Send + 'c>> {
        Box::pin(async move {
            let Some(op) = self.op.take() else {
                return false;
            };
            match op(conn, rules).await {
                Ok(v) => {
                    self.outcome = Some(v);
                    true
                }
                // Run alone, the request meets its error again and reports it.
                Err(_) => false,
            }
        })
    }

    fn finish(self: Box<Self>, committed: bool) {
        let out = match (committed, self.outcome) {
            (true, Some(v)) => Batched::Done(v),
            _ => Batched::Alone,
        };
        // The caller may have gone away (client disconnected); the work stands regardless.
        let _ = self.reply.send(out);
    }

    fn queued_at(&self) -> Instant {
        self.queued_at
    }
}

/// Handle to one batching task.
#[derive(Clone)]
pub(super) struct Batcher {
    tx: mpsc::Sender<Box<dyn Queued>>,
}

impl Batcher {
    /// Starts a batcher whose transactions open with `begin` (a `BEGIN` with its isolation
    /// level, and the transaction's settings) on connections of `pool`, at most
    /// `max_batch` requests each, `runners` transactions at once (each takes the next batch
    /// off the shared queue while the others run theirs), counted in `metrics` (the
    /// write-batch figures).
    pub(super) fn spawn(
        pool: PgPool,
        rules: Rules,
        begin: &'static str,
        max_batch: usize,
        runners: usize,
        metrics: Arc<Metrics>,
    ) -> (Batcher, Vec<JoinHandle<()>>) {
        let (tx, rx) = mpsc::channel(QUEUE_DEPTH);
        let rx = Arc::new(Mutex::new(rx));
        let ctx = Arc::new((pool, rules, metrics));
        let tasks = (0..runners.max(1))
            .map(|_| tokio::spawn(run(ctx.clone(), begin, max_batch.max(1), rx.clone())))
            .collect();
        (Batcher { tx }, tasks)
    }

    /// Queues `op` and waits until the batch it ran in has committed (or was rolled back).
    pub(super) async fn run<T, F>(&self, op: F) -> Batched<T>
    where
        T: Send + 'static,
        F: for<'c> FnOnce(&'c mut PgConnection, &'c Rules) -> BatchFuture<'c, T> + Send + 'static,
    {
        let (reply, rx) = oneshot::channel();
        let q = Request {
            queued_at: Instant::now(),
            op: Some(op),
            outcome: None,
            reply,
        };
        if self.tx.send(Box::new(q)).await.is_err() {
            return Batched::Alone;
        }
        rx.await.unwrap_or(Batched::Alone)
    }
}

/// The queue the runners of one batcher share.
type SharedQueue = Arc<Mutex<mpsc::Receiver<Box<dyn Queued>>>>;

/// One runner: the next batch off the queue, run, replied to; until the queue closes.
async fn run(
    ctx: Arc<(PgPool, Rules, Arc<Metrics>)>,
    begin: &'static str,
    max_batch: usize,
    rx: SharedQueue,
) {
    let (pool, rules, metrics) = (&ctx.0, &ctx.1, &*ctx.2);
    // The runner keeps its connection from one batch to the next: taking one from the pool
    // costs a round trip (the pool's liveness check) that every batch would pay.
    let mut held: Option<PoolConnection<Postgres>> = None;
    loop {
        let mut batch = {
            let mut rx = rx.lock().await;
            let Some(first) = rx.recv().await else {
                return;
            };
            let mut batch = vec![first];
            while batch.len() < max_batch {
                match rx.try_recv() {
                    Ok(q) => batch.push(q),
                    Err(_) => break,
                }
            }
            batch
        };
        let started = Instant::now();
        for q in &batch {
            metrics
                .write_queue_wait
                .observe(started.saturating_duration_since(q.queued_at()));
        }
        let committed = run_batch(pool, &mut held, rules, begin, &mut batch, metrics).await;
        metrics.write_transaction.observe(started.elapsed());
        if committed {
            Metrics::add(&metrics.write_batches, 1);
            Metrics::add(&metrics.write_batch_requests, batch.len() as u64);
        }
        for q in batch {
            q.finish(committed);
        }
    }
}

/// Runs the batch in one transaction on the runner's connection (`held`, taken from `pool`
/// when there is none); true when it committed. After a batch that did not commit the
/// connection goes back to the pool (it may be broken: the pool checks it before handing it
/// out again).
async fn run_batch(
    pool: &PgPool,
    held: &mut Option<PoolConnection<Postgres>>,
    rules: &Rules,
    begin: &'static str,
    batch: &mut [Box<dyn Queued>],
    metrics: &Metrics,
) -> bool {
    let conn = match held {
        Some(conn) => conn,
        None => match pool.acquire().await {
            Ok(conn) => held.insert(conn),
            Err(_) => return false,
        },
    };
    let committed = run_on(conn, rules, begin, batch, metrics).await;
    if !committed {
        *held = None;
    }
    committed
}

/// [`run_batch`] on one connection.
async fn run_on(
    conn: &mut PgConnection,
    rules: &Rules,
    begin: &'static str,
    batch: &mut [Box<dyn Queued>],
    metrics: &Metrics,
) -> bool {
    let Ok(mut tx) = conn.begin_with(begin).await else {
        return false;
    };
    for q in batch.iter_mut() {
        if !q.run(&mut tx, rules).await {
            // Rolled back when dropped as well; an explicit rollback returns the connection
            // clean at once.
            let _ = tx.rollback().await;
            return false;
        }
    }
    let commit = Instant::now();
    let ok = tx.commit().await.is_ok();
    metrics.write_commit.observe(commit.elapsed());
    ok
}
