//! A study the guarantees are checked on: uploaded policies scored by AM in stage 1, the top α
//! kept for FQE in stage 2, with results a scripted worker posts.

use opesel_protocol::jobs::{ClaimRequest, ClaimedJob, CompleteRequest, JobResult, JobSpec};
use opesel_protocol::studies::StudySpec;
use opesel_protocol::{ArtifactHash, StudyId};
use opesel_server::coordinator::sha256_hex;
use opesel_server::Coordinator;
use opesel_testkit::fixtures::{policy_net, simulated_dataset, uploaded_am_spec};

/// The hash of an artifact the fixtures upload.
pub fn artifact(name: &str) -> ArtifactHash {
    sha256_hex(name.as_bytes())
}

/// Uploads a small simulated dataset and `n` policies plus the model artifacts the scripted
/// results name; returns the dataset's id and the policies.
pub async fn upload(c: &Coordinator, n: usize) -> (ArtifactHash, Vec<ArtifactHash>) {
    let dataset = simulated_dataset(5, 3);
    let id = dataset.info.id.clone();
    c.put_dataset(dataset).await.expect("dataset");
    for name in ["am-model", "q-model"] {
        c.put_artifact(artifact(name), name.as_bytes().to_vec())
            .await
            .expect("artifact");
    }
    let mut policies = Vec::new();
    for i in 0..n {
        // Real networks of the simulator's shape: the coordinator checks uploaded candidates
        // against the validation data when the study is created.
        let bytes = policy_net(i as u64);
        let h = sha256_hex(&bytes);
        c.put_artifact(h.clone(), bytes).await.expect("policy");
        policies.push(h);
    }
    (id, policies)
}

/// The spec of an AM → FQE study of uploaded policies keeping `alpha`.
pub fn spec(dataset: &ArtifactHash, policies: &[ArtifactHash], alpha: u32) -> StudySpec {
    let mut spec = uploaded_am_spec(dataset, policies, alpha);
    spec.name = Some("conformance".into());
    spec
}

/// Uploads what a study of `n` candidates needs and submits it.
pub async fn study(c: &Coordinator, n: usize, alpha: u32) -> StudyId {
    let (ds, policies) = upload(c, n).await;
    c.create_study(spec(&ds, &policies, alpha))
        .await
        .expect("study")
}

/// Claims one job now (no wait).
pub async fn claim(c: &Coordinator, worker: &str) -> Option<ClaimedJob> {
    c.claim(ClaimRequest {
        worker_id: worker.into(),
        kinds: vec![],
        wait_ms: 0,
    })
    .await
    .expect("claim")
}

/// The scripted result of a job: AM scores from `am_scores` by candidate, FQE scores equal
/// to the candidate's index (its refits spread above it).
pub fn result_for(job: &ClaimedJob, am_scores: &[f64]) -> JobResult {
    match &job.spec {
        JobSpec::FitAmModels(_) => JobResult::FitAmModels {
            model: artifact("am-model"),
        },
        JobSpec::Am(a) => JobResult::Am {
            score: Some(am_scores[a.candidate.candidate as usize]),
            uncertainty: None,
            undefined: None,
        },
        JobSpec::Fqe(f) => JobResult::Fqe {
            score: Some(f.candidate.candidate as f64),
            q_model: artifact("q-model"),
            uncertainty: None,
            undefined: None,
        },
        // Refit b of candidate k scores k + b/100.
        JobSpec::FqeRefit(r) => JobResult::FqeRefit {
            replicate: r.replicate,
            score: r.candidate.candidate as f64 + 0.01 * f64::from(r.replicate),
        },
        other => panic!("the fixture study has no {:?} job", other.kind()),
    }
}

/// The completion of `job` by its lease.
pub fn completion(job: &ClaimedJob, am_scores: &[f64]) -> CompleteRequest {
    CompleteRequest {
        attempt: job.attempt,
        lease_token: job.lease_token,
        idempotency_key: format!("job-{}-attempt-{}", job.job_id.0, job.attempt),
        result: result_for(job, am_scores),
        artifacts: vec![],
        cpu_seconds: 0.5,
        wall_seconds: 0.75,
    }
}

/// Claims and completes jobs until none is claimable; returns how many.
pub async fn drain(c: &Coordinator, am_scores: &[f64]) -> usize {
    let mut n = 0;
    while let Some(job) = claim(c, "drain").await {
        c.complete(job.job_id, completion(&job, am_scores))
            .await
            .expect("complete");
        n += 1;
    }
    n
}
