//! The real binary as separate processes on 127.0.0.1: `opesel server` and two `opesel worker`
//! processes run a study submitted with the CLI; and a chaos run in which workers are
//! SIGKILLed at seeded random moments and the coordinator is killed and restarted twice on the
//! same database file — the study still completes, every job has exactly one stored result
//! and none is left running. Every loop is bounded in count and time.

use std::path::{Path, PathBuf};
use std::process::Output;
use std::time::{Duration, Instant};

use opesel_protocol::studies::{Stage1, StudyState};
use sqlx::Row;

use opesel_testkit::client::Api;
use opesel_testkit::fixtures::tabular_spec;
use opesel_testkit::processes::{self, start_server_at, stdout_of, submit_and_watch, Proc};

const TOKEN: &str = "process-test-token";

/// `opesel server` on `db` at `listen` with `extra` flags, its log kept in `log` beside the
/// database.
fn start_server(db: &Path, listen: &str, extra: &[&str], log: &str) -> (Proc, String) {
    let log = db.with_file_name(log);
    start_server_at(db.to_str().unwrap(), listen, TOKEN, extra, &log)
}

fn start_worker(url: &str, cache: &Path, id: &str) -> Proc {
    processes::start_worker(url, TOKEN, cache, id, &[])
}

/// The CLI against the coordinator at `url`, with this test's token.
fn cli(url: &str, args: &[&str]) -> Output {
    processes::cli(url, TOKEN, args)
}

#[test]
fn server_and_two_worker_processes_run_a_study_submitted_by_the_cli() {
    let dir = tempfile::tempdir().unwrap();
    let (_server, url) = start_server(
        &dir.path().join("opesel.db"),
        "127.0.0.1:0",
        &[],
        "server.log",
    );
    let _w1 = start_worker(&url, &dir.path().join("c1"), "w1");
    let _w2 = start_worker(&url, &dir.path().join("c2"), "w2");

    let train = stdout_of(&cli(
        &url,
        &["dataset", "simulate", "--episodes", "300", "--seed", "1"],
    ));
    let val = stdout_of(&cli(
        &url,
        &["dataset", "simulate", "--episodes", "300", "--seed", "2"],
    ));
    let spec = format!(
        r#"{{"name":"processes","training_dataset":"{train}","validation_dataset":"{val}",
        "candidates":{{"type":"fqi_grid","iterations":9,"snapshots":[0,1,2,3,4,5,6,7,8,9]}},
        "selection":{{"stage1":"wis","stage2":"fqe","alpha":3}},
        "ground_truth":true,"approximator":"tabular","seed":1}}"#
    );
    let id = submit_and_watch(&url, TOKEN, &dir.path().join("spec.json"), &spec, 120);
    let figs = dir.path().join("figs");
    let out = cli(
        &url,
        &[
            "study",
            "report",
            &id,
            "--json",
            "--svg",
            figs.to_str().unwrap(),
        ],
    );
    let report: opesel_protocol::studies::StudyReport =
        serde_json::from_str(&stdout_of(&out)).expect("report JSON");
    assert_eq!(report.state, StudyState::Completed);
    assert_eq!(report.candidates.len(), 10);
    assert_eq!(report.compute.stage2_candidates, 3);
    assert!(report.chosen.is_some() && report.chosen_regret.is_some());
    for name in [
        "scores_vs_truth.svg",
        "regret_vs_alpha.svg",
        "cost_vs_alpha.svg",
    ] {
        let svg = std::fs::read_to_string(figs.join(name)).expect(name);
        assert!(svg.contains("class=\"point\""), "{name} has points");
    }
    let text = stdout_of(&cli(&url, &["study", "report", &id]));
    let chosen = report.chosen.unwrap();
    assert!(
        text.contains(&format!("Chosen policy: candidate {} ", chosen.candidate)),
        "{text}"
    );
}

/// splitmix64: the seeded choices of the chaos test.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: u64) -> u64 {
        self.next() % n
    }
}

#[test]
fn study_survives_killed_workers_and_two_coordinator_restarts() {
    let dir = tempfile::tempdir().unwrap();
    let db: PathBuf = dir.path().join("opesel.db");
    // Short leases so a killed worker's job comes back within seconds; a short restart grace;
    // attempts to spare, since kills can land on the same job more than once.
    let server_opts = [
        "--lease-ttl-ms",
        "2000",
        "--startup-grace-ms",
        "1000",
        "--max-attempts",
        "25",
    ];
    let (server, url) = start_server(&db, "127.0.0.1:0", &server_opts, "server-0.log");
    let listen = url.trim_start_matches("http://").to_owned();
    let mut server = Some(server);
    let caches: Vec<PathBuf> = (0..2)
        .map(|i| dir.path().join(format!("cache-{i}")))
        .collect();
    let mut workers: Vec<Option<Proc>> = (0..2)
        .map(|i| Some(start_worker(&url, &caches[i], &format!("w{i}"))))
        .collect();

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let api = Api::new(&url, TOKEN);
    let (train, val) = rt.block_on(api.train_and_validation(5000)).unwrap();
    // AM as stage 1 is one job per candidate: 96 AM + 24 FQE + training, models and truth.
    let spec = tabular_spec(&train, &val, 96, Stage1::Am, 24);
    let study = rt.block_on(api.submit(&spec)).unwrap();

    let mut rng = Rng(0x5eed_cafe);
    let start = Instant::now();
    let limit = Duration::from_secs(100);
    let mut restarts = 0;
    let mut kills = 0;
    let mut incarnation = 0;
    let mut finished = None;
    let mut running_at_restart = Vec::new();
    // Every 0.5-1.5 s: kill a random worker (and start a new one on its cache); in the first two
    // rounds restart the coordinator too; after both restarts, stop as soon as the study is no
    // longer running. (The restarts do not wait on the study: on a fast machine it can finish
    // within three seconds, and a restart gated on a later round was then skipped.)
    for round in 0..200 {
        assert!(
            start.elapsed() < limit,
            "study not finished after {limit:?}"
        );
        // The first pause is short, so the first restart lands early in the study.
        let pause = if round == 0 {
            200
        } else {
            500 + rng.below(1000)
        };
        std::thread::sleep(Duration::from_millis(pause));
        let status = rt.block_on(api.status(study.id)).ok();
        let running = matches!(&status, Some(s) if s.state == StudyState::Running);
        if restarts == 2 && !running {
            if let Some(s) = status {
                finished = Some(s);
                break;
            }
        }
        let victim = rng.below(2) as usize;
        drop(workers[victim].take()); // SIGKILL
        kills += 1;
        incarnation += 1;
        workers[victim] = Some(start_worker(
            &url,
            &caches[victim],
            &format!("w{victim}-{incarnation}"),
        ));
        if restarts < 2 && round < 2 {
            running_at_restart.push(running);
            drop(server.take()); // SIGKILL the coordinator too
            let (s, u) = start_server(
                &db,
                &listen,
                &server_opts,
                &format!("server-{}.log", restarts + 1),
            );
            assert_eq!(u, url, "restarted on the same address");
            server = Some(s);
            restarts += 1;
        }
    }
    let status = match finished {
        Some(s) => s,
        None => rt.block_on(api.wait(study.id, Duration::from_secs(30))),
    };
    assert_eq!(restarts, 2, "the coordinator was restarted twice");
    // The first restart lands 0.2 s after the submission, while the study runs (it has over 120
    // jobs); the second may find it finished, which must change nothing below.
    assert!(
        running_at_restart[0],
        "the first restart hit a running study: {running_at_restart:?}"
    );
    assert!(kills >= 2, "workers were killed ({kills})");
    eprintln!(
        "chaos: {kills} worker kills, 2 restarts, finished after {:?}",
        start.elapsed()
    );
    assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);
    let report = rt.block_on(api.report(study.id)).unwrap();
    assert_eq!(report.compute.stage2_candidates, 24);

    // Stop everything, then read the database itself.
    drop(workers);
    drop(server);
    rt.block_on(async {
        let url = format!("sqlite://{}?mode=ro", db.display());
        let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
        let sid = study.id.to_string();
        let rows = sqlx::query(
            "SELECT j.id, j.state, (SELECT COUNT(*) FROM results r WHERE r.job_id = j.id) AS n, \
             (SELECT COUNT(*) FROM attempts a WHERE a.job_id = j.id AND a.outcome = 'completed') \
             AS done FROM jobs j WHERE j.study_id = ?1",
        )
        .bind(&sid)
        .fetch_all(&pool)
        .await
        .unwrap();
        assert!(
            rows.len() >= 100,
            "a study of at least 100 jobs: {}",
            rows.len()
        );
        for row in &rows {
            let id: i64 = row.get("id");
            let state: String = row.get("state");
            let n: i64 = row.get("n");
            let done: i64 = row.get("done");
            assert_eq!(state, "completed", "job {id}");
            assert_eq!(n, 1, "job {id} has exactly one stored result");
            assert_eq!(done, 1, "job {id} completed by exactly one attempt");
        }
        let running: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM jobs WHERE state = 'running'")
            .fetch_one(&pool)
            .await
            .unwrap();
        assert_eq!(running, 0, "no job left running");
        pool.close().await;
    });
}
