-- Estimates that cannot be computed (no supported episode, a non-finite value): the score is
-- NULL and `undefined_reason` says why; exactly one of the two is set. SQLite cannot drop a
-- NOT NULL constraint in place, so the table is rebuilt with its rows.
CREATE TABLE scores_v3 (
    study_id         TEXT NOT NULL REFERENCES studies (id),
    candidate        INTEGER NOT NULL,
    estimator        TEXT NOT NULL,
    score            REAL,
    job_id           INTEGER NOT NULL REFERENCES jobs (id),
    uncertainty      TEXT,   -- JSON ScoreUncertainty, NULL when none
    undefined_reason TEXT,   -- why the estimate is undefined, NULL when it is defined
    PRIMARY KEY (study_id, candidate, estimator),
    CHECK ((score IS NULL) <> (undefined_reason IS NULL))
);
INSERT INTO scores_v3 (study_id, candidate, estimator, score, job_id, uncertainty)
    SELECT study_id, candidate, estimator, score, job_id, uncertainty FROM scores;
DROP TABLE scores;
ALTER TABLE scores_v3 RENAME TO scores;
