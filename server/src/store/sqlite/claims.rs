//! The claim statement, and a write batch's claims sent as one query.
//!
//! The statement picks the first claimable job and leases it atomically. On SQLite the single
//! writer serializes claims (the claims of one batch run one after the other and each sees the
//! previous one's lease), so two claims never pick the same row and no `SKIP LOCKED` is
//! needed. Available jobs come off the partial index jobs_available in (priority, id) order;
//! retryable jobs qualify once retry_at has passed (partial index jobs_retryable), for their
//! last worker only once the cut-off the workflow computes has (`claims::own_retry_due`).

use std::collections::HashMap;

use sqlx::{Row, SqliteConnection};
use uuid::Uuid;

use opesel_protocol::jobs::{ClaimedJob, JobKind};

use super::tx::SqliteTx;
use crate::store::codec::to_json;
use crate::store::{ClaimParams, StoreResult};
use crate::workflow::claims;
use crate::workflow::model::{Applied, Effects, GrantedLease, Rules};

/// Leases the first claimable job. Its parameters are plain `?`s bound in order of appearance
/// by [`bind_claim`], so several claims can share one multi-statement query ([`claim_batch`]).
pub(super) const CLAIM_SQL: &str = "UPDATE jobs
         SET state = 'running', attempt = attempt + 1, lease_token = ?, lease_expires_at = ?,
             worker_id = ?, claimed_at = ?, updated_at = ?, retry_at = NULL
         WHERE id = (
             SELECT id FROM (
                 SELECT id, priority FROM (
                     SELECT id, priority FROM jobs
                     WHERE state = 'available'
                       AND (? IS NULL OR kind IN (SELECT value FROM json_each(?)))
                     ORDER BY priority, id LIMIT 1)
                 UNION ALL
                 SELECT id, priority FROM (
                     SELECT id, priority FROM jobs
                     WHERE state = 'retryable' AND retry_at <= ?
                       AND (? IS NULL OR kind IN (SELECT value FROM json_each(?)))
                       AND (worker_id IS NOT ? OR retry_at <= ?)
                     ORDER BY priority, id LIMIT 1)
             ) ORDER BY priority, id LIMIT 1)
         RETURNING id, kind, study_id, attempt, spec, lease_token";

type SqliteQuery<'q> = sqlx::query::Query<'q, sqlx::Sqlite, sqlx::sqlite::SqliteArguments<'q>>;

/// Binds one [`CLAIM_SQL`]'s parameters, in their order of appearance.
pub(super) fn bind_claim<'q>(
    q: SqliteQuery<'q>,
    worker_id: &str,
    kinds: &Option<String>,
    token: Uuid,
    expires_at: i64,
    now: i64,
    own_retry_due: i64,
) -> SqliteQuery<'q> {
    q.bind(token.to_string())
        .bind(expires_at)
        .bind(worker_id.to_owned())
        .bind(now)
        .bind(now)
        .bind(kinds.clone())
        .bind(kinds.clone())
        .bind(now)
        .bind(kinds.clone())
        .bind(kinds.clone())
        .bind(worker_id.to_owned())
        .bind(own_retry_due)
}

/// The kinds filter as the statement takes it (a JSON array, or NULL for all).
pub(super) fn kinds_filter(kinds: &[JobKind]) -> StoreResult<Option<String>> {
    if kinds.is_empty() {
        return Ok(None);
    }
    Ok(Some(to_json(
        &kinds.iter().map(|k| k.as_str()).collect::<Vec<_>>(),
    )?))
}

/// The lease a [`CLAIM_SQL`] row granted.
pub(super) fn granted(r: &sqlx::sqlite::SqliteRow) -> StoreResult<GrantedLease> {
    Ok(GrantedLease {
        id: r.try_get("id")?,
        kind: r.try_get("kind")?,
        study_id: r.try_get("study_id")?,
        attempt: r.try_get::<i64, _>("attempt")? as u32,
        spec: r.try_get("spec")?,
    })
}

/// Runs the claims of one write batch in a single round trip to the connection's thread:
/// `prefix` (the batch's `BEGIN IMMEDIATE`), then one [`CLAIM_SQL`] per claim, in order, as
/// one multi-statement query. Each granted row is matched to its claim by its fresh lease
/// token. A claim whose job cannot be handed out (unreadable spec; the workflow buries it) is
/// then claimed again alone.
///
/// An `Err` means the query failed (the batch cannot commit); otherwise each claim has its
/// own outcome, in the order of `claims`.
pub(super) async fn claim_batch(
    rules: &Rules,
    conn: &mut SqliteConnection,
    prefix: &str,
    batch: &[(&ClaimParams, i64)],
) -> StoreResult<Vec<StoreResult<Applied<Option<ClaimedJob>>>>> {
    let mut sql = String::from(prefix);
    let mut args = Vec::with_capacity(batch.len());
    for (params, _) in batch {
        args.push((kinds_filter(&params.kinds), Uuid::new_v4()));
        if !sql.is_empty() {
            sql.push_str(";\n");
        }
        sql.push_str(CLAIM_SQL);
    }
    let mut q = sqlx::query(&sql);
    for ((params, now), (kinds, token)) in batch.iter().zip(&args) {
        // A kinds filter that cannot be encoded matches nothing here; its claim reports the
        // error below.
        let kinds = kinds.as_ref().ok().cloned().flatten();
        let expires = *now + rules.lease_ttl_ms;
        let own_due = claims::own_retry_due(rules, *now);
        q = bind_claim(q, &params.worker_id, &kinds, *token, expires, *now, own_due);
    }
    let rows = q.fetch_all(&mut *conn).await?;
    let mut leases: HashMap<String, GrantedLease> = HashMap::new();
    for row in rows {
        leases.insert(row.try_get("lease_token")?, granted(&row)?);
    }
    let mut out = Vec::with_capacity(batch.len());
    let mut tx = SqliteTx(conn);
    for ((params, now), (kinds, token)) in batch.iter().zip(args) {
        if let Err(e) = kinds {
            out.push(Err(e));
            continue;
        }
        let Some(lease) = leases.remove(&token.to_string()) else {
            out.push(Ok(Applied::quiet(None)));
            continue;
        };
        let mut fx = Effects::default();
        let mut job = claims::hand_out(&mut tx, rules, &mut fx, &lease, token, *now).await?;
        if job.is_none() {
            job = claims::claim(&mut tx, rules, &mut fx, params, *now).await?;
        }
        out.push(Ok(Applied {
            value: job,
            effects: fx,
        }));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    //! The claims of one write batch share one query: each must still get its own job.

    use std::sync::Arc;

    use opesel_protocol::jobs::{ClaimedJob, CompleteRequest, JobKind, JobResult, JobSpec};
    use opesel_protocol::studies::{
        CandidateSource, SelectionPlan, Stage1, Stage2, StudySpec, UploadedPolicy,
    };
    use opesel_protocol::{Approximator, Convention};

    use super::super::writer::Atomicity;
    use super::super::{SqliteStore, StoreSettings};
    use super::*;
    use crate::config::Backoff;
    use crate::coordinator::sha256_hex;
    use crate::metrics::Metrics;
    use crate::store::{NewDataset, Store};

    const NOW: i64 = 1_000_000;

    async fn store(dir: &std::path::Path) -> SqliteStore {
        let settings = StoreSettings {
            lease_ttl_ms: 60_000,
            heartbeat_interval_ms: 10_000,
            default_max_attempts: 3,
            max_lease_expiries: 10,
            backoff: Backoff::default(),
            retry_elsewhere_ms: 2_000,
            max_write_batch: 64,
            wal_size_limit_bytes: 1 << 20,
            max_db_pages: None,
            skip_quick_check: false,
            one_step_scores: true,
        };
        SqliteStore::open(&dir.join("s.db"), settings, Arc::new(Metrics::default()))
            .await
            .unwrap()
    }

    /// A study of three uploaded policies scored by AM, the top two kept for FQE.
    async fn study(s: &SqliteStore) {
        let ds = ope::sepsis::convert::generate(
            &ope::sepsis::SepsisMdp::new(),
            &ope::sepsis::convert::GenerateOptions {
                behavior: ope::sepsis::Behavior::Uniform,
                episodes: 5,
                seed: 3,
                skip: 0,
                convention: ope::dataset::Convention::Native,
            },
        )
        .unwrap();
        let dataset = NewDataset::of(
            &ds,
            ds.to_json_vec(),
            opesel_protocol::datasets::DatasetOrigin::Uploaded,
        );
        let id = dataset.info.id.clone();
        s.put_dataset(dataset, NOW).await.unwrap();
        let mut policies = Vec::new();
        for name in ["p0", "p1", "p2", "model", "q"] {
            let h = sha256_hex(name.as_bytes());
            s.put_artifact(h.clone(), name.as_bytes().to_vec(), NOW)
                .await
                .unwrap();
            if name.starts_with('p') {
                policies.push(UploadedPolicy {
                    name: name.into(),
                    policy: h,
                });
            }
        }
        let spec = StudySpec {
            name: Some("paths".into()),
            training_dataset: id.clone(),
            validation_dataset: id,
            candidates: CandidateSource::Uploaded { policies },
            selection: SelectionPlan {
                stage1: Stage1::Am,
                stage2: Stage2::Fqe,
                alpha: 2,
                epsilon: 0.01,
                horizon: 20,
                extra_estimators: vec![],
                rule: Default::default(),
                gate_rule: Default::default(),
            },
            ground_truth: false,
            convention: Convention::Native,
            approximator: Approximator::Neural,
            networks: Default::default(),
            seed: 0,
            max_attempts: None,
            uncertainty: Default::default(),
            behavior: Default::default(),
            behavior_table: None,
        };
        s.create_study(spec, NOW).await.unwrap();
    }

    async fn claim(s: &SqliteStore, now: i64) -> ClaimedJob {
        s.claim(
            ClaimParams {
                worker_id: "w".into(),
                kinds: vec![],
            },
            now,
        )
        .await
        .unwrap()
        .value
        .expect("a claimable job")
    }

    fn result_for(job: &ClaimedJob) -> JobResult {
        match &job.spec {
            JobSpec::FitAmModels(_) => JobResult::FitAmModels {
                model: sha256_hex(b"model"),
            },
            // Distinct scores, so the gate's ranking is fixed: candidate 2, then 1.
            JobSpec::Am(a) => JobResult::Am {
                score: Some(a.candidate.candidate as f64 * 0.25),
                uncertainty: None,
                undefined: None,
            },
            JobSpec::Fqe(f) => JobResult::Fqe {
                score: Some(f.candidate.candidate as f64 * 0.5),
                q_model: sha256_hex(b"q"),
                uncertainty: None,
                undefined: None,
            },
            other => panic!("unexpected job {:?}", other.kind()),
        }
    }

    fn request(job: &ClaimedJob) -> CompleteRequest {
        CompleteRequest {
            attempt: job.attempt,
            lease_token: job.lease_token,
            idempotency_key: format!("key-{}", job.job_id.0),
            result: result_for(job),
            artifacts: vec![],
            cpu_seconds: 0.5,
            wall_seconds: 0.75,
        }
    }

    async fn finish(s: &SqliteStore, job: &ClaimedJob, now: i64) {
        s.complete(job.job_id, request(job), now).await.unwrap();
    }

    /// The claims of one batch: each gets its own job or none, by its own kinds filter, in
    /// the order they were queued.
    #[tokio::test]
    async fn batched_claims_each_get_their_own_job() {
        let dir = tempfile::tempdir().unwrap();
        let s = store(dir.path()).await;
        study(&s).await;
        let fit = claim(&s, NOW + 10).await;
        finish(&s, &fit, NOW + 11).await;
        // Three AM jobs are available; five claims ask, one of them for FQE jobs only.
        let params = |kinds: Vec<JobKind>, w: &str| ClaimParams {
            worker_id: w.into(),
            kinds,
        };
        let claims = [
            (params(vec![JobKind::Fqe], "fqe-only"), NOW + 20),
            (params(vec![], "a"), NOW + 20),
            (params(vec![JobKind::Am], "b"), NOW + 20),
            (params(vec![], "c"), NOW + 20),
            (params(vec![], "d"), NOW + 20),
        ];
        let out = s
            .writer
            .write(Atomicity::Savepoint, move |conn, ctx| {
                Box::pin(async move {
                    let claims: Vec<(&ClaimParams, i64)> =
                        claims.iter().map(|(p, now)| (p, *now)).collect();
                    claim_batch(&ctx.rules, conn, "", &claims).await
                })
            })
            .await
            .unwrap();
        let got: Vec<Option<ClaimedJob>> = out.into_iter().map(|r| r.unwrap().value).collect();
        assert!(got[0].is_none(), "no FQE job yet");
        assert!(got[4].is_none(), "three jobs for four AM claims");
        let ids: Vec<i64> = got[1..4]
            .iter()
            .map(|j| j.as_ref().expect("a job").job_id.0)
            .collect();
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "queue order: {ids:?}");
        for j in got[1..4].iter().flatten() {
            assert_eq!(j.kind, JobKind::Am);
            assert_eq!(j.attempt, 1);
            assert_eq!(j.lease_expires_at, NOW + 20 + 60_000);
        }
        // Each lease is the one stored, under its own worker.
        let leases: Vec<(i64, String, String)> = sqlx::query_as(
            "SELECT id, worker_id, lease_token FROM jobs WHERE state = 'running' ORDER BY id",
        )
        .fetch_all(&s.reader)
        .await
        .unwrap();
        let expected: Vec<(i64, String, String)> = got[1..4]
            .iter()
            .flatten()
            .zip(["a", "b", "c"])
            .map(|(j, w)| (j.job_id.0, w.to_owned(), j.lease_token.to_string()))
            .collect();
        assert_eq!(leases, expected);
    }
}
