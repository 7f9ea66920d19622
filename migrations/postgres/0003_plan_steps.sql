-- A study planned in steps (SQLite's single writer is held one step at a time): the position
-- its planning goes on from, NULL once the study is fully planned. PostgreSQL plans a study in
-- one transaction and leaves it NULL; the column keeps the two schemas alike.
ALTER TABLE studies ADD COLUMN plan_next BIGINT;
