//! Tunables of the coordinator, passed explicitly (no globals) so tests can shrink them.

/// Retry schedule: the delay before retry `k` (after the k-th failed attempt) is
/// `base_ms · 2^(k−1)`, multiplied by a factor drawn uniformly from `[1 − jitter, 1 + jitter]`,
/// then capped at `max_ms`. The draw is a hash of (seed, job, attempt), so it is reproducible.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    /// Delay before the first retry.
    pub base_ms: i64,
    /// Upper bound on any delay.
    pub max_ms: i64,
    /// Relative jitter in `[0, 1)`; spreads retries of jobs that failed together.
    pub jitter: f64,
    /// Seed of the jitter draws.
    pub seed: u64,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            base_ms: 1_000,
            max_ms: 5 * 60_000,
            jitter: 0.25,
            seed: 0,
        }
    }
}

/// SQLite's largest string or blob (its default `SQLITE_MAX_LENGTH`): an artifact is one blob,
/// so an upload over this could never be stored.
pub const SQLITE_MAX_BLOB_BYTES: usize = 1_000_000_000;

/// The default upload limit: 512 MiB, well below [`SQLITE_MAX_BLOB_BYTES`] (the limit when
/// artifacts are stored in the database only). With artifact files it may be raised up to
/// [`MAX_FILE_UPLOAD_BYTES`].
pub const DEFAULT_MAX_UPLOAD_BYTES: usize = 512 << 20;

/// The default upload limit with artifact files: 2 GiB, twice what one SQLite blob held,
/// and a dataset of that size still parses in a few GiB of memory.
pub const DEFAULT_FILE_UPLOAD_BYTES: usize = 2 << 30;

/// The largest upload limit with artifact files (64 GiB): files have no blob limit, but a
/// dataset is parsed into memory (several times its JSON size), so a larger one could not be
/// used anyway; plain artifacts of that size stream through in bounded memory.
pub const MAX_FILE_UPLOAD_BYTES: usize = 64 << 30;

/// The default inline threshold: artifacts of at most 1 MiB stay in the database (one read,
/// no file), larger ones are files when an artifact directory is in use.
pub const DEFAULT_INLINE_ARTIFACT_BYTES: usize = 1 << 20;

/// The default [`Config::max_inline_simulated_episodes`]: a simulation of this size takes the
/// coordinator about half a second and 100 MB at its peak (see the README's simulate section);
/// larger ones run on workers.
pub const DEFAULT_MAX_INLINE_SIMULATED_EPISODES: u32 = 20_000;

/// Everything the coordinator needs to know besides its database and clock.
#[derive(Debug, Clone)]
pub struct Config {
    /// Bearer tokens accepted on every endpoint but health, in both roles (several, for
    /// rotation).
    pub tokens: Vec<String>,
    /// Tokens of the worker role only: claim, heartbeat, complete, fail, release, artifacts.
    pub worker_tokens: Vec<String>,
    /// Tokens of the client role only: datasets, studies, reports, cancel, artifacts.
    pub client_tokens: Vec<String>,
    /// How long a lease lasts without a heartbeat.
    pub lease_ttl_ms: i64,
    /// Heartbeat period suggested to workers (a fraction of the lease).
    pub heartbeat_interval_ms: i64,
    /// Attempts per job unless the study says otherwise.
    pub default_max_attempts: u32,
    /// Lease expiries a job may suffer without using up an attempt: a worker that died (killed,
    /// its machine lost) says nothing about the job, so expiries draw on this separate, larger
    /// budget; beyond it the job is dead (a job whose every worker dies is itself suspect).
    pub max_lease_expiries: u32,
    /// Retry schedule.
    pub backoff: Backoff,
    /// A retry prefers another worker: a job whose last attempt was worker W's is offered to
    /// the other workers from its retry time, and to W only this much later, so a worker that
    /// fails everything (a broken disk) does not take every retry, while a one-worker fleet
    /// still gets its job back (coordinator clock; 0 offers it to everyone at once).
    pub retry_elsewhere_ms: i64,
    /// How often the background reaper looks for expired leases (real time).
    pub reaper_interval_ms: u64,
    /// After a start, the reaper waits this long (coordinator clock) before reclaiming, so
    /// workers that kept computing while the coordinator was down can still report.
    pub startup_grace_ms: i64,
    /// Longest long-poll a claim may ask for.
    pub max_claim_wait_ms: u64,
    /// Body limit of dataset and artifact uploads, and the largest dataset stored. Without an
    /// artifact directory it must stay below SQLite's blob limit ([`SQLITE_MAX_BLOB_BYTES`]),
    /// which every stored artifact then is; with one, at most [`MAX_FILE_UPLOAD_BYTES`].
    pub max_upload_bytes: usize,
    /// Where artifacts larger than `inline_artifact_bytes` are stored as files named by their
    /// hash. SQLite: `None` means the directory `<db>.artifacts` beside the database file;
    /// PostgreSQL: files only when this is set (every replica must see the same directory),
    /// otherwise artifacts stay in the database.
    pub artifact_dir: Option<std::path::PathBuf>,
    /// Artifacts of at most this many bytes stay in the database even with an artifact
    /// directory.
    pub inline_artifact_bytes: usize,
    /// Body limit of every other request.
    pub max_body_bytes: usize,
    /// Largest simulation a `POST /v1/datasets/simulate` may ask for.
    pub max_simulated_episodes: u32,
    /// Largest simulation the coordinator runs itself, answering with the dataset at once;
    /// a larger one is planned as a `generate_dataset` job a worker runs (202).
    pub max_inline_simulated_episodes: u32,
    /// Largest cost of one simulation, `skip + 4 · episodes` (see
    /// [`crate::coordinator::simulation_cost`]): about 1.5 µs of coordinator CPU per unit.
    pub max_simulation_cost: u64,
    /// Most write requests committed together in one transaction (group commit); 1 gives
    /// every request its own transaction and fsync. On PostgreSQL it bounds the claims, and
    /// the completions, that share one transaction.
    pub max_write_batch: usize,
    /// PostgreSQL: answer a claim only once its commit is flushed to disk. Off (the default),
    /// a claim's commit waits for no WAL flush; the flush of any later commit, its job's
    /// completion first, makes it durable, so no acknowledged completion depends on a claim
    /// a crash could lose (see the PostgreSQL store's doc). SQLite flushes every commit.
    pub flush_claims: bool,
    /// How long a finished study's terminal jobs keep their bulky data (specs, per-attempt
    /// error texts) before maintenance prunes it (coordinator clock).
    pub retention_ms: i64,
    /// How often the background maintenance (pruning, WAL checkpoint) runs (real time).
    pub maintenance_interval_ms: u64,
    /// The write-ahead log is truncated back to this size when it is reset, and a checkpoint
    /// that finds it larger truncates it.
    pub wal_size_limit_bytes: u64,
    /// After a shutdown signal, how long (real time) the coordinator keeps serving workers'
    /// reports while refusing new claims: it waits until no lease is outstanding (every
    /// running job completed, failed or was released) or this long, whichever is first. A
    /// job that outlasts it keeps its lease (the shutdown expires nothing); its worker reports
    /// to the restarted coordinator, within `startup_grace_ms`.
    pub drain_timeout_ms: u64,
    /// Then, once new connections are refused, how long (real time) requests still in flight
    /// get to finish; after it `serve` returns anyway and the database is closed.
    pub close_timeout_ms: u64,
    /// Largest size of the database file in bytes (rounded down to 4 KiB pages); a write that
    /// would grow it further is answered like a full disk (503). `None`: no limit but the
    /// disk's.
    pub max_db_bytes: Option<u64>,
    /// Skip the integrity check (`PRAGMA quick_check`) of the database at start.
    pub skip_quick_check: bool,
    /// Record plain score completions in one step (the default). Off, every completion takes
    /// the general path: the store conformance suite compares the two.
    pub one_step_scores: bool,
    /// Longest wait for a request's head, and the idle time after which a keep-alive
    /// connection is closed (real time).
    pub header_read_timeout_ms: u64,
    /// Most client connections open at once; more wait in the listen backlog.
    pub max_connections: usize,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            tokens: Vec::new(),
            worker_tokens: Vec::new(),
            client_tokens: Vec::new(),
            lease_ttl_ms: 60_000,
            heartbeat_interval_ms: 15_000,
            default_max_attempts: 3,
            max_lease_expiries: 10,
            backoff: Backoff::default(),
            retry_elsewhere_ms: 2_000,
            reaper_interval_ms: 1_000,
            startup_grace_ms: 60_000,
            max_claim_wait_ms: 30_000,
            max_upload_bytes: DEFAULT_MAX_UPLOAD_BYTES,
            artifact_dir: None,
            inline_artifact_bytes: DEFAULT_INLINE_ARTIFACT_BYTES,
            max_body_bytes: 4 << 20,
            max_simulated_episodes: 1_000_000,
            max_inline_simulated_episodes: DEFAULT_MAX_INLINE_SIMULATED_EPISODES,
            max_simulation_cost: 4_000_000,
            max_write_batch: 64,
            flush_claims: false,
            retention_ms: 7 * 24 * 3_600_000,
            maintenance_interval_ms: 60_000,
            wal_size_limit_bytes: 64 << 20,
            // Within the 30 s a process manager (systemd, Kubernetes) gives by default
            // between SIGTERM and SIGKILL, with room for the close.
            drain_timeout_ms: 10_000,
            close_timeout_ms: 5_000,
            max_db_bytes: None,
            skip_quick_check: false,
            one_step_scores: true,
            header_read_timeout_ms: 20_000,
            max_connections: 4_096,
        }
    }
}
