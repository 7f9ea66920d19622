-- The coordinator's schema on PostgreSQL: the same tables, columns, constraints and indexes as
-- ../0001_coordinator.sql (SQLite), with PostgreSQL's types. A test in the test kit checks
-- that both schemas have the same tables, columns and indexes, so keep them in step.
--
-- Types: BIGINT for every SQLite INTEGER (ids, counts, millisecond times), BOOLEAN for the
-- 0/1 flags, DOUBLE PRECISION for REAL, BYTEA for BLOB. JSON columns stay TEXT (serde_json
-- of the protocol types named in the SQLite schema's comments), as the row codecs read them.
--
-- Times are BIGINT milliseconds since the Unix epoch taken from the coordinator's clock.

-- Bytes of every dataset, policy and fitted model, named by the SHA-256 of the bytes.
CREATE TABLE artifacts (
    sha256     TEXT PRIMARY KEY,
    size       BIGINT NOT NULL CHECK (size >= 0),
    bytes      BYTEA NOT NULL,
    created_at BIGINT NOT NULL
);

-- What we know about each dataset; its bytes are the artifact with the same hash.
CREATE TABLE datasets (
    id          TEXT PRIMARY KEY REFERENCES artifacts (sha256),
    episodes    BIGINT NOT NULL,
    steps       BIGINT NOT NULL,
    feature_dim BIGINT NOT NULL,
    n_actions   BIGINT NOT NULL,
    n_states    BIGINT,
    gamma       DOUBLE PRECISION NOT NULL,
    size        BIGINT NOT NULL,
    origin      TEXT NOT NULL,          -- JSON DatasetOrigin
    created_at  BIGINT NOT NULL
);

CREATE TABLE studies (
    id           TEXT PRIMARY KEY,      -- UUID
    name         TEXT,
    spec         TEXT NOT NULL,         -- JSON StudySpec
    state        TEXT NOT NULL CHECK (state IN ('running', 'completed', 'failed', 'cancelled')),
    n_candidates BIGINT NOT NULL,
    gate         TEXT,                  -- JSON GateDecision, set once by the gate
    chosen       TEXT,                  -- JSON ChosenPolicy, set once at completion
    error        TEXT,
    created_at   BIGINT NOT NULL,
    finished_at  BIGINT
);
CREATE INDEX studies_created ON studies (created_at DESC);

-- The candidates of a study in canonical order (idx breaks every tie).
CREATE TABLE candidates (
    study_id   TEXT NOT NULL REFERENCES studies (id),
    idx        BIGINT NOT NULL,
    name       TEXT NOT NULL,
    hyper      TEXT,                    -- JSON FqiCandidate for trained candidates
    train_key  TEXT,                    -- job_key of the train_candidates job producing it
    policy     TEXT REFERENCES artifacts (sha256),
    true_value DOUBLE PRECISION,
    kept       BOOLEAN,                 -- kept / pruned by the gate, NULL before it
    PRIMARY KEY (study_id, idx)
);

CREATE TABLE jobs (
    id               BIGINT GENERATED ALWAYS AS IDENTITY PRIMARY KEY,
    study_id         TEXT REFERENCES studies (id),
    job_key          TEXT NOT NULL,     -- unique in its study: 'train:3', 'wis', 'fqe:5', ...
    kind             TEXT NOT NULL,
    stage            TEXT NOT NULL,
    candidate        BIGINT,            -- for per-candidate jobs
    dedup_key        TEXT,              -- auxiliary models: kind|dataset|settings, shared by studies
    state            TEXT NOT NULL CHECK (state IN
                        ('pending', 'available', 'running', 'completed', 'retryable', 'dead', 'cancelled')),
    spec             TEXT,              -- JSON JobSpec, built when the job becomes available
    attempt          BIGINT NOT NULL DEFAULT 0,    -- number of leases granted so far
    max_attempts     BIGINT NOT NULL,
    lease_token      TEXT,
    lease_expires_at BIGINT,
    worker_id        TEXT,
    claimed_at       BIGINT,
    retry_at         BIGINT,
    priority         BIGINT NOT NULL DEFAULT 0,
    last_error       TEXT,
    created_at       BIGINT NOT NULL,
    updated_at       BIGINT NOT NULL,
    finished_at      BIGINT,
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
    job_id     BIGINT NOT NULL REFERENCES jobs (id),
    depends_on BIGINT NOT NULL REFERENCES jobs (id),
    PRIMARY KEY (job_id, depends_on)
);
CREATE INDEX job_deps_reverse ON job_deps (depends_on, job_id);

-- One row per finished lease: how it ended, its error and its cost.
CREATE TABLE attempts (
    job_id       BIGINT NOT NULL REFERENCES jobs (id),
    attempt      BIGINT NOT NULL,
    worker_id    TEXT,
    lease_token  TEXT,
    claimed_at   BIGINT,
    finished_at  BIGINT NOT NULL,
    outcome      TEXT NOT NULL CHECK (outcome IN ('completed', 'failed', 'expired', 'cancelled', 'released')),
    error        TEXT,
    retryable    BOOLEAN,
    cpu_seconds  DOUBLE PRECISION,
    wall_seconds DOUBLE PRECISION,
    PRIMARY KEY (job_id, attempt)
);

-- Exactly one result per job (the primary key is the guarantee).
CREATE TABLE results (
    job_id          BIGINT PRIMARY KEY REFERENCES jobs (id),
    attempt         BIGINT NOT NULL,
    lease_token     TEXT NOT NULL,
    idempotency_key TEXT NOT NULL,
    result          TEXT NOT NULL,      -- JSON JobResult
    artifacts       TEXT NOT NULL,      -- JSON array of hashes
    response        TEXT NOT NULL,      -- JSON CompleteResponse, replayed to identical re-posts
    cpu_seconds     DOUBLE PRECISION NOT NULL,
    wall_seconds    DOUBLE PRECISION NOT NULL,
    created_at      BIGINT NOT NULL
);

-- Every estimate of every candidate, keyed by the estimator that produced it.
CREATE TABLE scores (
    study_id  TEXT NOT NULL REFERENCES studies (id),
    candidate BIGINT NOT NULL,
    estimator TEXT NOT NULL,
    score     DOUBLE PRECISION NOT NULL,
    job_id    BIGINT NOT NULL REFERENCES jobs (id),
    PRIMARY KEY (study_id, candidate, estimator)
);

-- Fitted auxiliary models by (kind, dataset, settings), reused across studies.
CREATE TABLE aux_models (
    kind       TEXT NOT NULL,
    dataset    TEXT NOT NULL,
    settings   TEXT NOT NULL,
    artifact   TEXT NOT NULL REFERENCES artifacts (sha256),
    job_id     BIGINT NOT NULL REFERENCES jobs (id),
    created_at BIGINT NOT NULL,
    PRIMARY KEY (kind, dataset, settings)
);
