-- The coordinator's schema: content-addressed artifacts and datasets, studies and their
-- candidates, the job DAG with leases, per-attempt history, results and the scores they carry.
--
-- Times are INTEGER milliseconds since the Unix epoch taken from the coordinator's clock.
-- JSON columns hold serde_json of the protocol types named in their comments.

-- Bytes of every dataset, policy and fitted model, named by the SHA-256 of the bytes.
CREATE TABLE artifacts (
    sha256     TEXT PRIMARY KEY,
    size       INTEGER NOT NULL CHECK (size >= 0),
    bytes      BLOB NOT NULL,
    created_at INTEGER NOT NULL
);

-- What we know about each dataset; its bytes are the artifact with the same hash.
CREATE TABLE datasets (
    id          TEXT PRIMARY KEY REFERENCES artifacts (sha256),
    episodes    INTEGER NOT NULL,
    steps       INTEGER NOT NULL,
    feature_dim INTEGER NOT NULL,
    n_actions   INTEGER NOT NULL,
    n_states    INTEGER,
    gamma       REAL NOT NULL,
    size        INTEGER NOT NULL,
    origin      TEXT NOT NULL,          -- JSON DatasetOrigin
    created_at  INTEGER NOT NULL
);

CREATE TABLE studies (
    id           TEXT PRIMARY KEY,      -- UUID
    name         TEXT,
    spec         TEXT NOT NULL,         -- JSON StudySpec
    state        TEXT NOT NULL CHECK (state IN ('running', 'completed', 'failed', 'cancelled')),
    n_candidates INTEGER NOT NULL,
    gate         TEXT,                  -- JSON GateDecision, set once by the gate
    chosen       TEXT,                  -- JSON ChosenPolicy, set once at completion
    error        TEXT,
    created_at   INTEGER NOT NULL,
    finished_at  INTEGER
);
CREATE INDEX studies_created ON studies (created_at DESC);

-- The candidates of a study in canonical order (idx breaks every tie).
CREATE TABLE candidates (
    study_id   TEXT NOT NULL REFERENCES studies (id),
    idx        INTEGER NOT NULL,
    name       TEXT NOT NULL,
    hyper      TEXT,                    -- JSON FqiCandidate for trained candidates
    train_key  TEXT,                    -- job_key of the train_candidates job producing it
    policy     TEXT REFERENCES artifacts (sha256),
    true_value REAL,
    kept       INTEGER,                 -- 1 kept / 0 pruned by the gate, NULL before it
    PRIMARY KEY (study_id, idx)
);

CREATE TABLE jobs (
    id               INTEGER PRIMARY KEY,
    study_id         TEXT REFERENCES studies (id),
    job_key          TEXT NOT NULL,     -- unique in its study: 'train:3', 'wis', 'fqe:5', ...
    kind             TEXT NOT NULL,
    stage            TEXT NOT NULL,
    candidate        INTEGER,           -- for per-candidate jobs
    dedup_key        TEXT,              -- auxiliary models: kind|dataset|settings, shared by studies
    state            TEXT NOT NULL CHECK (state IN
                        ('pending', 'available', 'running', 'completed', 'retryable', 'dead', 'cancelled')),
    spec             TEXT,              -- JSON JobSpec, built when the job becomes available
    attempt          INTEGER NOT NULL DEFAULT 0,   -- number of leases granted so far
    max_attempts     INTEGER NOT NULL,
    lease_token      TEXT,
    lease_expires_at INTEGER,
    worker_id        TEXT,
    claimed_at       INTEGER,
    retry_at         INTEGER,
    priority         INTEGER NOT NULL DEFAULT 0,
    last_error       TEXT,
    created_at       INTEGER NOT NULL,
    updated_at       INTEGER NOT NULL,
    finished_at      INTEGER,
    UNIQUE (study_id, job_key)
);
-- The claim takes the first available job in (priority, id) order straight off this index.
CREATE INDEX jobs_available ON jobs (priority, id) WHERE state = 'available';
-- Retryable jobs become claimable when retry_at passes; the claim range-scans this index.
CREATE INDEX jobs_retryable ON jobs (retry_at) WHERE state = 'retryable';
-- The reaper looks only at running jobs, by lease expiry.
CREATE INDEX jobs_running_lease ON jobs (lease_expires_at) WHERE state = 'running';
CREATE INDEX jobs_study_state ON jobs (study_id, state);
-- At most one live job per auxiliary model: a second study depends on it instead of refitting.
CREATE UNIQUE INDEX jobs_dedup_live ON jobs (dedup_key)
    WHERE dedup_key IS NOT NULL AND state NOT IN ('dead', 'cancelled');

-- job_id waits for depends_on.
CREATE TABLE job_deps (
    job_id     INTEGER NOT NULL REFERENCES jobs (id),
    depends_on INTEGER NOT NULL REFERENCES jobs (id),
    PRIMARY KEY (job_id, depends_on)
);
CREATE INDEX job_deps_reverse ON job_deps (depends_on, job_id);

-- One row per finished lease: how it ended, its error and its cost.
CREATE TABLE attempts (
    job_id       INTEGER NOT NULL REFERENCES jobs (id),
    attempt      INTEGER NOT NULL,
    worker_id    TEXT,
    lease_token  TEXT,
    claimed_at   INTEGER,
    finished_at  INTEGER NOT NULL,
    outcome      TEXT NOT NULL CHECK (outcome IN ('completed', 'failed', 'expired', 'cancelled', 'released')),
    error        TEXT,
    retryable    INTEGER,
    cpu_seconds  REAL,
    wall_seconds REAL,
    PRIMARY KEY (job_id, attempt)
);

-- Exactly one result per job (the primary key is the guarantee).
CREATE TABLE results (
    job_id          INTEGER PRIMARY KEY REFERENCES jobs (id),
    attempt         INTEGER NOT NULL,
    lease_token     TEXT NOT NULL,
    idempotency_key TEXT NOT NULL,
    result          TEXT NOT NULL,      -- JSON JobResult
    artifacts       TEXT NOT NULL,      -- JSON array of hashes
    response        TEXT NOT NULL,      -- JSON CompleteResponse, replayed to identical re-posts
    cpu_seconds     REAL NOT NULL,
    wall_seconds    REAL NOT NULL,
    created_at      INTEGER NOT NULL
);

-- Every estimate of every candidate, keyed by the estimator that produced it.
CREATE TABLE scores (
    study_id  TEXT NOT NULL REFERENCES studies (id),
    candidate INTEGER NOT NULL,
    estimator TEXT NOT NULL,
    score     REAL NOT NULL,
    job_id    INTEGER NOT NULL REFERENCES jobs (id),
    PRIMARY KEY (study_id, candidate, estimator)
);

-- Fitted auxiliary models by (kind, dataset, settings), reused across studies.
CREATE TABLE aux_models (
    kind       TEXT NOT NULL,
    dataset    TEXT NOT NULL,
    settings   TEXT NOT NULL,
    artifact   TEXT NOT NULL REFERENCES artifacts (sha256),
    job_id     INTEGER NOT NULL REFERENCES jobs (id),
    created_at INTEGER NOT NULL,
    PRIMARY KEY (kind, dataset, settings)
);
