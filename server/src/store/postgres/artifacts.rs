//! Content-addressed bytes and dataset summaries (PostgreSQL).

use sqlx::{PgConnection, PgPool, Row};

use opesel_protocol::datasets::{DatasetInfo, DatasetOrigin};
use opesel_protocol::jobs::ArtifactInfo;
use opesel_protocol::ArtifactHash;

use crate::store::codec::{from_json, to_json};
use crate::store::{NewDataset, StoreResult, StoredArtifact};

pub(super) async fn put_artifact(
    conn: &mut PgConnection,
    hash: &ArtifactHash,
    bytes: &[u8],
    now: i64,
) -> StoreResult<ArtifactInfo> {
    let size = bytes.len() as u64;
    // One statement. The hash was verified by the caller; equal hashes mean
    // equal bytes, so a conflicting insert is a no-op and uploads are idempotent.
    let r = sqlx::query(
        "INSERT INTO artifacts (sha256, size, bytes, created_at) VALUES ($1, $2, $3, $4)
         ON CONFLICT (sha256) DO NOTHING",
    )
    .bind(hash.as_str())
    .bind(size as i64)
    .bind(bytes)
    .bind(now)
    .execute(conn)
    .await?;
    Ok(ArtifactInfo {
        sha256: hash.clone(),
        bytes: size,
        created: r.rows_affected() == 1,
    })
}

pub(super) async fn put_artifact_file(
    conn: &mut PgConnection,
    hash: &ArtifactHash,
    size: u64,
    now: i64,
) -> StoreResult<ArtifactInfo> {
    // The file is durable before this row is written; an artifact already stored (in a row
    // or a file) keeps its row.
    let r = sqlx::query(
        "INSERT INTO artifacts (sha256, size, bytes, created_at, in_file)
         VALUES ($1, $2, $3, $4, $5)
         ON CONFLICT (sha256) DO NOTHING",
    )
    .bind(hash.as_str())
    .bind(size as i64)
    .bind(&[][..] as &[u8])
    .bind(now)
    .bind(true)
    .execute(conn)
    .await?;
    Ok(ArtifactInfo {
        sha256: hash.clone(),
        bytes: size,
        created: r.rows_affected() == 1,
    })
}

pub(super) async fn get_artifact(
    reader: &PgPool,
    hash: ArtifactHash,
) -> StoreResult<Option<StoredArtifact>> {
    // Reader pool; artifacts are immutable once written, any snapshot is good.
    let row = sqlx::query("SELECT bytes, size, in_file FROM artifacts WHERE sha256 = $1")
        .bind(hash.as_str())
        .fetch_optional(reader)
        .await?;
    let Some(r) = row else { return Ok(None) };
    Ok(Some(if r.try_get::<bool, _>("in_file")? {
        StoredArtifact::File {
            size: r.try_get::<i64, _>("size")? as u64,
        }
    } else {
        StoredArtifact::Inline(r.try_get("bytes")?)
    }))
}

pub(super) async fn put_dataset(
    tx: &mut PgConnection,
    ds: &NewDataset,
    now: i64,
) -> StoreResult<DatasetInfo> {
    let info = &ds.info;
    // One transaction: the artifact and its dataset row appear together or not at all.
    sqlx::query(
        "INSERT INTO artifacts (sha256, size, bytes, created_at, in_file)
         VALUES ($1, $2, $3, $4, $5)
         ON CONFLICT (sha256) DO NOTHING",
    )
    .bind(info.id.as_str())
    .bind(info.bytes as i64)
    .bind(&ds.bytes[..])
    .bind(now)
    .bind(ds.in_file)
    .execute(&mut *tx)
    .await?;
    // Same transaction; a dataset already stored keeps its first provenance.
    let created = insert_dataset(&mut *tx, info, now).await?;
    let stored = read_dataset(tx, &info.id).await?;
    let mut stored =
        stored.ok_or_else(|| crate::store::StoreError::Corrupt("dataset vanished".into()))?;
    stored.created = created;
    Ok(stored)
}

pub(super) async fn get_dataset(
    reader: &PgPool,
    id: &ArtifactHash,
) -> StoreResult<Option<DatasetInfo>> {
    let mut conn = reader.acquire().await?;
    read_dataset(&mut conn, id).await
}

pub(super) async fn read_dataset(
    conn: &mut sqlx::PgConnection,
    id: &ArtifactHash,
) -> StoreResult<Option<DatasetInfo>> {
    // Plain read; dataset rows never change after insertion.
    let row = sqlx::query(
        "SELECT episodes, steps, feature_dim, n_actions, n_states, gamma, size, origin, created_at
         FROM datasets WHERE id = $1",
    )
    .bind(id.as_str())
    .fetch_optional(conn)
    .await?;
    let Some(r) = row else { return Ok(None) };
    let origin: String = r.try_get("origin")?;
    Ok(Some(DatasetInfo {
        id: id.clone(),
        episodes: r.try_get::<i64, _>("episodes")? as u64,
        steps: r.try_get::<i64, _>("steps")? as u64,
        feature_dim: r.try_get::<i64, _>("feature_dim")? as u32,
        n_actions: r.try_get::<i64, _>("n_actions")? as u32,
        n_states: r.try_get::<Option<i64>, _>("n_states")?.map(|n| n as u32),
        gamma: r.try_get("gamma")?,
        bytes: r.try_get::<i64, _>("size")? as u64,
        origin: from_json::<DatasetOrigin>("dataset origin", &origin)?,
        created_at: r.try_get("created_at")?,
        created: false,
    }))
}

/// Inserts a dataset's row (its summary and provenance) unless one with its id exists;
/// true when this call inserted it.
pub(super) async fn insert_dataset(
    conn: &mut PgConnection,
    info: &DatasetInfo,
    now: i64,
) -> StoreResult<bool> {
    // In the caller's transaction (an upload's, or the completion of a simulation job); a
    // dataset already stored keeps its first row.
    let r = sqlx::query(
        "INSERT INTO datasets (id, episodes, steps, feature_dim, n_actions, n_states, gamma, size,
                               origin, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10)
         ON CONFLICT (id) DO NOTHING",
    )
    .bind(info.id.as_str())
    .bind(info.episodes as i64)
    .bind(info.steps as i64)
    .bind(info.feature_dim as i64)
    .bind(info.n_actions as i64)
    .bind(info.n_states.map(|n| n as i64))
    .bind(info.gamma)
    .bind(info.bytes as i64)
    .bind(to_json(&info.origin)?)
    .bind(now)
    .execute(conn)
    .await?;
    Ok(r.rows_affected() == 1)
}
