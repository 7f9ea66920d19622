-- Simulations too large to run inside the coordinator, planned as generate_dataset jobs that
-- belong to no study. A simulation is named by the SHA-256 of its canonical request, so the
-- same request finds the same row; `job_id` is its latest job (a failed simulation asked for
-- again gets a new one). Its state, error and dataset are read off that job and its result.
CREATE TABLE simulations (
    id         TEXT PRIMARY KEY,        -- SHA-256 of the canonical SimulateRequest JSON
    request    TEXT NOT NULL,           -- JSON SimulateRequest (canonical)
    job_id     BIGINT NOT NULL REFERENCES jobs (id),
    created_at BIGINT NOT NULL,
    updated_at BIGINT NOT NULL
);
