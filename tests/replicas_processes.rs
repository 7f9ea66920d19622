//! Coordinator replicas end to end, as real processes on 127.0.0.1: one throwaway PostgreSQL
//! (the test kit's), two `opesel server --db postgres://…` replicas on it, two `opesel worker`
//! processes on each. A small tabular study is submitted through replica A and watched through
//! replica B; A is SIGKILLed mid-study (its workers lose their coordinator, their leases run
//! out and B's workers take the jobs over) and restarted on the same address. The study
//! completes, the database holds exactly one result and one completed attempt per job, and
//! the chosen policy equals the one the same study chooses on a SQLite coordinator.
//!
//! Every wait is bounded in time; every process is killed when the test ends.

use std::path::Path;
use std::time::{Duration, Instant};

use opesel_protocol::jobs::JobState;
use opesel_protocol::studies::{ChosenPolicy, Stage1, StudySpec, StudyState, StudyStatus};
use opesel_testkit::postgres;
use sqlx::Row as _;

use opesel_testkit::client::Api;
use opesel_testkit::fixtures::{sim, tabular_spec};
use opesel_testkit::processes::{start_server_at, start_worker, Proc};

const TOKEN: &str = "replicas-test-token";

/// Short leases, so the jobs of the killed replica's workers come back within seconds, and a
/// short reaper grace after a start.
const SERVER_OPTS: [&str; 6] = [
    "--lease-ttl-ms",
    "2000",
    "--startup-grace-ms",
    "1000",
    "--max-attempts",
    "10",
];

/// The bound of the whole study on either backend.
const STUDY_LIMIT: Duration = Duration::from_secs(120);

/// Two workers on the coordinator at `url`, caches and ids named after `tag`.
fn two_workers(url: &str, dir: &Path, tag: &str) -> Vec<Proc> {
    (0..2)
        .map(|i| {
            let id = format!("{tag}-w{i}");
            start_worker(url, TOKEN, &dir.join(format!("cache-{id}")), &id, &[])
        })
        .collect()
}

/// The study both backends run: AM as stage 1 is one job per candidate, so it is long enough
/// (about a hundred jobs) to be cut in the middle and for the restarted replica to take part,
/// and small enough for seconds of CPU.
async fn submit(api: &Api) -> StudyStatus {
    let train = api.simulate(&sim(3000, 11)).await.unwrap();
    let val = api.simulate(&sim(3000, 12)).await.unwrap();
    let spec: StudySpec = tabular_spec(&train, &val, 100, Stage1::Am, 10);
    api.submit(&spec).await.unwrap()
}

fn unix_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64
}

fn count(status: &StudyStatus, state: JobState) -> u32 {
    status.jobs_by_state.get(&state).copied().unwrap_or(0)
}

fn total(status: &StudyStatus) -> u32 {
    status.jobs_by_state.values().sum()
}

/// The same study on a one-file SQLite coordinator with two workers: its chosen policy.
fn chosen_on_sqlite(rt: &tokio::runtime::Runtime, dir: &Path) -> ChosenPolicy {
    let db = dir.join("opesel.db");
    let (_server, url) = start_server_at(
        db.to_str().unwrap(),
        "127.0.0.1:0",
        TOKEN,
        &SERVER_OPTS,
        &dir.join("sqlite-server.log"),
    );
    let _workers = two_workers(&url, dir, "sqlite");
    let api = Api::new(&url, TOKEN);
    let study = rt.block_on(submit(&api));
    let status = rt.block_on(api.wait(study.id, STUDY_LIMIT));
    assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);
    status.chosen.expect("a chosen policy on SQLite")
}

#[test]
fn two_replicas_on_postgres_survive_a_killed_replica_and_choose_as_sqlite_does() {
    let Some(db) = postgres::postgres_or_skip() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let log_a = dir.path().join("replica-a.log");
    let (a, url_a) = start_server_at(db.url(), "127.0.0.1:0", TOKEN, &SERVER_OPTS, &log_a);
    let (_b, url_b) = start_server_at(
        db.url(),
        "127.0.0.1:0",
        TOKEN,
        &SERVER_OPTS,
        &dir.path().join("replica-b.log"),
    );
    let listen_a = url_a.trim_start_matches("http://").to_owned();
    let mut a = Some(a);
    let workers_a = two_workers(&url_a, dir.path(), "a");
    let _workers_b = two_workers(&url_b, dir.path(), "b");
    let api_a = Api::new(&url_a, TOKEN);
    let api_b = Api::new(&url_b, TOKEN);

    let study = rt.block_on(submit(&api_a));
    let start = Instant::now();

    // Watched through B: once a few jobs are done (and some remain), SIGKILL A.
    let at_kill = loop {
        assert!(
            start.elapsed() < STUDY_LIMIT,
            "no progress to cut into within {STUDY_LIMIT:?}"
        );
        let s = rt.block_on(api_b.status(study.id)).unwrap();
        assert_eq!(s.state, StudyState::Running, "finished before the kill");
        if count(&s, JobState::Completed) >= 5 {
            break s;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    drop(a.take()); // SIGKILL
    let remaining = total(&at_kill) - count(&at_kill, JobState::Completed);
    assert!(
        remaining > 10,
        "killed mid-study: {:?}",
        at_kill.jobs_by_state
    );
    // B keeps serving while A is away.
    std::thread::sleep(Duration::from_secs(3));
    let s = rt.block_on(api_b.status(study.id)).unwrap();
    assert!(
        count(&s, JobState::Completed) > count(&at_kill, JobState::Completed),
        "B made progress without A: {:?} then {:?}",
        at_kill.jobs_by_state,
        s.jobs_by_state
    );
    let restarted_ms = unix_ms();
    let (a, url) = start_server_at(db.url(), &listen_a, TOKEN, &SERVER_OPTS, &log_a);
    assert_eq!(url, url_a, "A restarted on its address");

    let status = rt.block_on(api_b.wait(study.id, STUDY_LIMIT));
    assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);
    // A, restarted, serves the same study.
    let via_a = rt.block_on(api_a.status(study.id)).unwrap();
    assert_eq!(via_a.state, StudyState::Completed);
    assert_eq!(via_a.chosen, status.chosen);
    let chosen = status.chosen.clone().expect("a chosen policy");
    drop(workers_a);
    drop(a);

    // Every job of the study: completed, exactly one stored result, exactly one completed
    // attempt (a lease that ran out while A was away ends as `expired`, never as a second
    // completion).
    let (expired, after_restart) = rt.block_on(async {
        let pool = sqlx::PgPool::connect(db.url()).await.unwrap();
        let rows = sqlx::query(
            "SELECT j.id, j.state, \
               (SELECT COUNT(*) FROM results r WHERE r.job_id = j.id) AS n, \
               (SELECT COUNT(*) FROM attempts t WHERE t.job_id = j.id \
                  AND t.outcome = 'completed') AS done \
             FROM jobs j WHERE j.study_id = $1",
        )
        .bind(study.id.to_string())
        .fetch_all(&pool)
        .await
        .unwrap();
        assert_eq!(rows.len() as u32, total(&status), "every job of the study");
        for row in &rows {
            let id: i64 = row.get("id");
            let state: String = row.get("state");
            let n: i64 = row.get("n");
            let done: i64 = row.get("done");
            assert_eq!(state, "completed", "job {id}");
            assert_eq!(n, 1, "job {id} has exactly one stored result");
            assert_eq!(done, 1, "job {id} completed by exactly one attempt");
        }
        let expired: i64 =
            sqlx::query_scalar("SELECT COUNT(*) FROM attempts WHERE outcome = 'expired'")
                .fetch_one(&pool)
                .await
                .unwrap();
        // Jobs A's workers completed after A restarted.
        let after_restart: i64 = sqlx::query_scalar(
            "SELECT COUNT(*) FROM attempts WHERE worker_id LIKE 'a-%' \
             AND outcome = 'completed' AND claimed_at >= $1",
        )
        .bind(restarted_ms)
        .fetch_one(&pool)
        .await
        .unwrap();
        pool.close().await;
        (expired, after_restart)
    });
    eprintln!(
        "replicas: {} jobs in {:.1} s, {expired} leases expired while replica A was away, \
         {after_restart} jobs completed through A after its restart",
        total(&status),
        start.elapsed().as_secs_f64()
    );
    // How many jobs went through A again depends on how soon its workers' backoff ends
    // before B's finish the study: reported, not asserted (A answering above is).

    let sqlite = chosen_on_sqlite(&rt, dir.path());
    assert_eq!(
        chosen.candidate, sqlite.candidate,
        "{chosen:?} vs {sqlite:?}"
    );
    assert_eq!(chosen.name, sqlite.name);
    assert_eq!(chosen.policy, sqlite.policy, "the same policy artifact");
    assert_eq!(chosen.stage2_score, sqlite.stage2_score);
}
