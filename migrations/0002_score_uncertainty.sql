-- Uncertainty of every score (additive): the interval, standard error, paired bootstrap
-- replicates and weight diagnostics the estimator job computed with the score.
ALTER TABLE scores ADD COLUMN uncertainty TEXT;   -- JSON ScoreUncertainty, NULL when none
