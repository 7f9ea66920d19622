//! Wake-ups across replicas: a coordinator that made jobs claimable says so on the
//! `opesel_jobs` channel (`NOTIFY`), and every coordinator on the database listens to it
//! (`LISTEN`) and wakes its long-polling claimers, so a job made available through one replica
//! is claimed through another at once (a waiting claimer does not poll the database).
//!
//! Each announcement carries its sender's replica id, so a coordinator ignores its own (it woke
//! its claimers already). Announcements are sent by one task per coordinator from a queue of
//! one: a burst of completions while one `NOTIFY` is on its way costs one more, not one each.
//! After the listening connection was lost and reopened, the claimers are woken once, for
//! whatever was announced meanwhile.

use std::sync::Arc;
use std::time::Duration;

use sqlx::postgres::{PgListener, PgPool};
use tokio::sync::{mpsc, Notify};
use tokio::task::JoinHandle;

/// The channel of announcements.
const CHANNEL: &str = "opesel_jobs";

/// The pause before listening again after the connection was lost (and before sending a failed
/// announcement again).
const RELISTEN_PAUSE: Duration = Duration::from_millis(500);

/// Most times one announcement is sent before it is given up (the claimers it was for still
/// look again when their long poll ends).
const ANNOUNCE_TRIES: usize = 20;

/// Starts the task that sends what is queued on the returned sender, one `NOTIFY` per burst.
pub(super) fn spawn_announcer(pool: PgPool, replica: String) -> (mpsc::Sender<()>, JoinHandle<()>) {
    let (tx, mut rx) = mpsc::channel::<()>(1);
    let task = tokio::spawn(async move {
        while rx.recv().await.is_some() {
            // The other replicas' claimers look again only when told (or when their long poll
            // ends): an announcement that failed is sent again while the pool is open.
            for _ in 0..ANNOUNCE_TRIES {
                let sent = sqlx::query("SELECT pg_notify($1, $2)")
                    .bind(CHANNEL)
                    .bind(&replica)
                    .execute(&pool)
                    .await;
                match sent {
                    Ok(_) => break,
                    Err(e) => {
                        tracing::debug!(error = %e, "announcing claimable jobs to the other replicas");
                    }
                }
                if pool.is_closed() {
                    return;
                }
                tokio::time::sleep(RELISTEN_PAUSE).await;
            }
        }
    });
    (tx, task)
}

/// Starts the task that wakes `claimers` whenever another replica announces jobs, until the
/// pool is closed.
pub(super) fn spawn_listener(
    pool: PgPool,
    replica: String,
    claimers: Arc<Notify>,
) -> JoinHandle<()> {
    tokio::spawn(async move {
        loop {
            match listen(&pool).await {
                Ok(mut listener) => {
                    // Whatever was announced while nobody listened.
                    claimers.notify_waiters();
                    loop {
                        match listener.recv().await {
                            Ok(n) if n.payload() != replica => claimers.notify_waiters(),
                            Ok(_) => {}
                            Err(e) => {
                                tracing::debug!(error = %e, "listening for other replicas' jobs");
                                break;
                            }
                        }
                    }
                }
                Err(e) => tracing::debug!(error = %e, "listening for other replicas' jobs"),
            }
            if pool.is_closed() {
                return;
            }
            tokio::time::sleep(RELISTEN_PAUSE).await;
        }
    })
}

async fn listen(pool: &PgPool) -> sqlx::Result<PgListener> {
    let mut listener = PgListener::connect_with(pool).await?;
    listener.listen(CHANNEL).await?;
    Ok(listener)
}
