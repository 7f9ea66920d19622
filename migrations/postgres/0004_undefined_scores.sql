-- Estimates that cannot be computed (no supported episode, a non-finite value): the score is
-- NULL and `undefined_reason` says why; exactly one of the two is set.
ALTER TABLE scores ALTER COLUMN score DROP NOT NULL;
ALTER TABLE scores ADD COLUMN undefined_reason TEXT;  -- NULL when the estimate is defined
ALTER TABLE scores ADD CONSTRAINT scores_defined_or_reason
    CHECK ((score IS NULL) <> (undefined_reason IS NULL));
