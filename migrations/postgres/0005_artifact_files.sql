-- Artifacts above the inline threshold are files named by their SHA-256 in the artifact
-- directory, written and fsynced before their row; such a row keeps its size and an empty
-- `bytes`, and `in_file` says where the bytes are.
ALTER TABLE artifacts ADD COLUMN in_file BOOLEAN NOT NULL DEFAULT FALSE;
