//! Claim + complete throughput of the coordinator on one SQLite file, and on PostgreSQL.
//!
//! 16 concurrent clients on loopback each loop {claim, complete} over HTTP until no job is
//! left; the same loop also runs calling the store directly (no HTTP). In the same process:
//! - `direct`, `http`: group commit (the default `max_write_batch`), request threads
//!   `DEFAULT_REQUEST_THREAD_NICE` steps below the writer, as `opesel server` runs them;
//! - `direct_unbatched`, `http_unbatched`: `max_write_batch = 1`, the baseline where every
//!   request is its own transaction and fsync;
//! - `http_same_priority`: group commit with the request threads at the writer's priority;
//! - `pg_direct`, `pg_http`: one coordinator on a PostgreSQL database (a throwaway cluster of
//!   the test kit, with `fsync` and `full_page_writes` turned back on so that a commit is as
//!   durable as SQLite's `synchronous = FULL`), claims and completions group-committed;
//! - `pg_http_unbatched`: `pg_http` with `max_write_batch = 1`, every request its own
//!   transaction and flushed commit;
//! - `pg_http_flush_claims`: `pg_http` with `flush_claims`, every claim's commit flushed too
//!   (by default only the completions' are: the PostgreSQL store's doc says why that is safe);
//! - `pg_http_two_replicas`: two coordinators on that database, each with its own HTTP
//!   listener and half of the clients;
//! - `pg_http_commit_delay`: `pg_http` with PostgreSQL's own group commit turned up
//!   (`commit_delay` 1 ms once 4 other transactions are open), and `pg_http_async_commit`:
//!   `pg_http` with `synchronous_commit = off`, a commit that waits for no flush at all. Their
//!   ratios to `pg_http` bound what batching commits could gain on PostgreSQL.
//!
//! Without PostgreSQL installed the `pg_*` runs are left out (the output says why).
//!
//! Prints one JSON object: jobs/s, claim latency percentiles, the writer's figures (mean
//! batch, busy fraction, commit share, queue wait) and CPU per job of each run (this process,
//! and on PostgreSQL the server's processes, from /proc), and the ratios between runs. With
//! `STATEMENTS=1` the cluster loads `pg_stat_statements` and each `pg_*` run lists the
//! statements that took the server the most time.
//!
//! `cargo bench -p opesel-server --bench claim_throughput` (JOBS=n to change the job count,
//! RUNS=http,direct to run only some of them).

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

use serde_json::json;

use opesel_protocol::jobs::{ClaimRequest, ClaimResponse, CompleteRequest, JobResult, JobSpec};
use opesel_protocol::JobId;
use opesel_server::coordinator::sha256_hex;
use opesel_server::{Config, Coordinator, SystemClock};
use opesel_testkit::fixtures::{policy_net, simulated_dataset, uploaded_am_spec};
use opesel_testkit::measure;

const CLIENTS: usize = 16;

/// A `pg_http` run of a quarter of the jobs before the measured `pg_*` runs, not reported: the
/// first run on a fresh cluster was measured up to 1.7 times slower than the same run after it
/// (and used 2.7 times the server CPU per job), which would favour whichever run comes second.
const WARM_UP: &str = "pg_warm_up";
const TOKEN: &str = "bench";

/// Where a run's coordinators keep their data.
enum Db<'a> {
    /// A SQLite file in this directory.
    Sqlite(&'a std::path::Path),
    /// A PostgreSQL database.
    Postgres(&'a str),
}

/// A coordinator on `db` (more than one may share a PostgreSQL database).
async fn open(db: &Db<'_>, max_write_batch: usize, flush_claims: bool) -> Arc<Coordinator> {
    let config = Config {
        tokens: vec![TOKEN.into()],
        max_write_batch,
        flush_claims,
        ..Config::default()
    };
    match db {
        Db::Sqlite(dir) => Coordinator::open(&dir.join("bench.db"), config, Arc::new(SystemClock))
            .await
            .expect("open"),
        Db::Postgres(url) => Coordinator::open_postgres(url, config, Arc::new(SystemClock))
            .await
            .expect("open PostgreSQL"),
    }
}

/// A coordinator with `jobs` AM jobs available (uploaded policies, AM models fitted).
async fn setup(
    db: &Db<'_>,
    jobs: usize,
    max_write_batch: usize,
    flush_claims: bool,
) -> Arc<Coordinator> {
    let c = open(db, max_write_batch, flush_claims).await;
    let dataset = simulated_dataset(20, 2);
    let id = dataset.info.id.clone();
    c.put_dataset(dataset).await.expect("dataset");
    let mut policies = Vec::new();
    for i in 0..jobs {
        // Real networks of the simulator's shape: the coordinator checks uploaded candidates
        // against the validation data when the study is created.
        let b = policy_net(i as u64);
        let h = sha256_hex(&b);
        c.put_artifact(h.clone(), b).await.expect("artifact");
        policies.push(h);
    }
    let mut spec = uploaded_am_spec(&id, &policies, 1);
    spec.name = Some("bench".into());
    c.create_study(spec).await.expect("study");
    c.put_artifact(q_model(), b"q-model".to_vec())
        .await
        .expect("q model");
    let fit = c
        .claim(ClaimRequest {
            worker_id: "setup".into(),
            kinds: vec![],
            wait_ms: 0,
        })
        .await
        .expect("claim")
        .expect("fit job");
    let model = b"am-model".to_vec();
    let h = sha256_hex(&model);
    c.put_artifact(h.clone(), model).await.expect("model");
    c.complete(
        fit.job_id,
        complete_req(&fit.spec, fit.attempt, fit.lease_token, Some(h)),
    )
    .await
    .expect("fit complete");
    c
}

/// The Q̂ artifact every FQE result of the bench names (uploaded in `setup`).
fn q_model() -> opesel_protocol::ArtifactHash {
    sha256_hex(b"q-model")
}

fn complete_req(
    spec: &JobSpec,
    attempt: u32,
    token: uuid::Uuid,
    model: Option<opesel_protocol::ArtifactHash>,
) -> CompleteRequest {
    let result = match (spec, model) {
        (JobSpec::FitAmModels(_), Some(m)) => JobResult::FitAmModels { model: m.clone() },
        (JobSpec::Am(a), _) => JobResult::Am {
            score: Some(a.candidate.candidate as f64),
            uncertainty: None,
            undefined: None,
        },
        (JobSpec::Fqe(f), Some(q)) => JobResult::Fqe {
            score: Some(f.candidate.candidate as f64),
            q_model: q,
            uncertainty: None,
            undefined: None,
        },
        (other, _) => panic!("unexpected job {:?}", other.kind()),
    };
    CompleteRequest {
        attempt,
        lease_token: token,
        idempotency_key: token.to_string(),
        result,
        artifacts: vec![],
        cpu_seconds: 0.01,
        wall_seconds: 0.01,
    }
}

struct Run {
    jobs: usize,
    seconds: f64,
    claim_latencies: Vec<Duration>,
    /// The writer's figures over the run (batch size, busy fraction, commit time).
    writer: serde_json::Value,
    /// CPU seconds the whole process (server, clients, SQLite) used during the run.
    cpu_seconds: f64,
    /// CPU seconds the PostgreSQL server's processes used during the run.
    postgres_cpu_seconds: Option<f64>,
}

/// CPU time (user + system) of this process so far, from /proc (Linux; 0 elsewhere).
fn process_cpu_seconds() -> f64 {
    measure::cpu_seconds("self").unwrap_or(0.0)
}

/// CPU seconds used so far by a PostgreSQL server: its postmaster and every process it
/// started (backends, WAL writer, checkpointer); a backend that exited is no longer counted,
/// so the runs keep their connections open while measured.
fn postgres_cpu_seconds(cluster: &opesel_testkit::postgres::Cluster) -> Option<f64> {
    measure::postgres_cpu_seconds(&cluster.dir().join("data"), measure::Reaped::Left)
}

/// The writer's counters at one moment; two of them give a run's figures.
#[derive(Clone, Copy)]
struct WriterCounters {
    batches: u64,
    requests: u64,
    /// Time the write lock was held (sum over transactions).
    busy: Duration,
    /// Time of the COMMITs (fsync) within it.
    commit: Duration,
    /// Time requests waited for the writer (sum over requests).
    queue_wait: Duration,
}

impl WriterCounters {
    fn read(c: &Coordinator) -> Self {
        let m = &c.metrics;
        WriterCounters {
            batches: m.write_batches.load(Ordering::Relaxed),
            requests: m.write_batch_requests.load(Ordering::Relaxed),
            busy: m.write_transaction.sum(),
            commit: m.write_commit.sum(),
            queue_wait: m.write_queue_wait.sum(),
        }
    }

    /// The writer's figures of a run of `seconds` that ended now.
    fn since(before: Self, c: &Coordinator, seconds: f64) -> serde_json::Value {
        let now = Self::read(c);
        let batches = (now.batches - before.batches).max(1) as f64;
        let requests = (now.requests - before.requests).max(1) as f64;
        let busy = (now.busy - before.busy).as_secs_f64();
        let commit = (now.commit - before.commit).as_secs_f64();
        json!({
            "mean_write_batch": requests / batches,
            "busy_fraction": busy / seconds,
            "commit_fraction_of_busy": commit / busy.max(1e-9),
            "ms_per_transaction": busy * 1e3 / batches,
            "ms_per_commit": commit * 1e3 / batches,
            "mean_queue_wait_ms": (now.queue_wait - before.queue_wait).as_secs_f64() * 1e3 / requests,
        })
    }
}

/// The clients over HTTP, spread evenly over the coordinators (replicas of one database).
async fn run_http(replicas: Vec<Arc<Coordinator>>) -> Run {
    let c = replicas[0].clone();
    let before = WriterCounters::read(&c);
    let cpu = process_cpu_seconds();
    let mut bases = Vec::new();
    let mut servers = Vec::new();
    for r in &replicas {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0")
            .await
            .expect("bind");
        bases.push(format!("http://{}", listener.local_addr().expect("addr")));
        servers.push(tokio::spawn(opesel_server::serve_with(
            r.clone(),
            listener,
            std::future::pending(),
        )));
    }
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(CLIENTS)
        .build()
        .expect("client");
    let start = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..CLIENTS {
        let (client, base) = (client.clone(), bases[w % bases.len()].clone());
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut n = 0;
            loop {
                let t = Instant::now();
                let r: ClaimResponse = client
                    .post(format!("{base}/v1/jobs/claim"))
                    .bearer_auth(TOKEN)
                    .json(&json!({"worker_id": format!("bench-{w}")}))
                    .send()
                    .await
                    .expect("claim")
                    .json()
                    .await
                    .expect("claim body");
                lat.push(t.elapsed());
                let Some(job) = r.job else { break };
                let req = complete_req(&job.spec, job.attempt, job.lease_token, Some(q_model()));
                let s = client
                    .post(format!("{base}/v1/jobs/{}/complete", job.job_id))
                    .bearer_auth(TOKEN)
                    .json(&req)
                    .send()
                    .await
                    .expect("complete")
                    .status();
                assert!(s.is_success(), "complete: {s}");
                n += 1;
            }
            (n, lat)
        }));
    }
    let mut jobs = 0;
    let mut claim_latencies = Vec::new();
    for t in tasks {
        let (n, lat) = t.await.expect("client");
        jobs += n;
        claim_latencies.extend(lat);
    }
    let seconds = start.elapsed().as_secs_f64();
    for server in servers {
        server.abort();
    }
    Run {
        jobs,
        seconds,
        claim_latencies,
        writer: WriterCounters::since(before, &c, seconds),
        cpu_seconds: process_cpu_seconds() - cpu,
        postgres_cpu_seconds: None,
    }
}

async fn run_direct(c: Arc<Coordinator>) -> Run {
    let before = WriterCounters::read(&c);
    let cpu = process_cpu_seconds();
    let start = Instant::now();
    let mut tasks = Vec::new();
    for w in 0..CLIENTS {
        let c = c.clone();
        tasks.push(tokio::spawn(async move {
            let mut lat = Vec::new();
            let mut n = 0;
            loop {
                let t = Instant::now();
                let job = c
                    .claim(ClaimRequest {
                        worker_id: format!("direct-{w}"),
                        kinds: vec![],
                        wait_ms: 0,
                    })
                    .await
                    .expect("claim");
                lat.push(t.elapsed());
                let Some(job) = job else { break };
                let req = complete_req(&job.spec, job.attempt, job.lease_token, Some(q_model()));
                c.complete(JobId(job.job_id.0), req)
                    .await
                    .expect("complete");
                n += 1;
            }
            (n, lat)
        }));
    }
    let mut jobs = 0;
    let mut claim_latencies = Vec::new();
    for t in tasks {
        let (n, lat) = t.await.expect("task");
        jobs += n;
        claim_latencies.extend(lat);
    }
    let seconds = start.elapsed().as_secs_f64();
    Run {
        jobs,
        seconds,
        claim_latencies,
        writer: WriterCounters::since(before, &c, seconds),
        cpu_seconds: process_cpu_seconds() - cpu,
        postgres_cpu_seconds: None,
    }
}

fn summary(mut r: Run) -> serde_json::Value {
    json!({
        "jobs": r.jobs,
        "seconds": r.seconds,
        "jobs_per_second": r.jobs as f64 / r.seconds,
        "claim_latency_ms": measure::latency_summary_ms(&mut r.claim_latencies),
        "writer": r.writer,
        "cpu_ms_per_job": r.cpu_seconds * 1e3 / r.jobs.max(1) as f64,
        "cpu_utilisation": r.cpu_seconds / r.seconds,
        "postgres_cpu_ms_per_job": r.postgres_cpu_seconds.map(|s| s * 1e3 / r.jobs.max(1) as f64),
        "postgres_cpu_utilisation": r.postgres_cpu_seconds.map(|s| s / r.seconds),
    })
}

/// A PostgreSQL cluster for the `pg_*` runs, with durable commits, or why there is none; with
/// `statements`, restarted with `pg_stat_statements` loaded.
fn postgres_cluster(statements: bool) -> Result<opesel_testkit::postgres::Cluster, String> {
    let cluster = opesel_testkit::postgres::Cluster::start().map_err(|e| e.to_string())?;
    // The test kit's clusters skip fsync; the bench compares durable commits.
    cluster.make_durable().map_err(|e| e.to_string())?;
    if statements {
        admin_sql(
            &cluster,
            &["ALTER SYSTEM SET shared_preload_libraries = 'pg_stat_statements'"],
        )
        .map_err(|e| e.to_string())?;
        cluster.crash().map_err(|e| e.to_string())?;
        cluster.start_again().map_err(|e| e.to_string())?;
        admin_sql(&cluster, &["CREATE EXTENSION pg_stat_statements"]).map_err(|e| e.to_string())?;
    }
    Ok(cluster)
}

/// Runs each statement on the cluster's `postgres` database.
fn admin_sql(cluster: &opesel_testkit::postgres::Cluster, sql: &[&str]) -> sqlx::Result<()> {
    tokio::runtime::Runtime::new()?.block_on(admin_sql_in(cluster, sql))
}

/// [`admin_sql`] inside a runtime.
async fn admin_sql_in(
    cluster: &opesel_testkit::postgres::Cluster,
    sql: &[&str],
) -> sqlx::Result<()> {
    use sqlx::Connection as _;
    let mut conn = sqlx::PgConnection::connect(&cluster.url("postgres")).await?;
    for s in sql {
        sqlx::raw_sql(s).execute(&mut conn).await?;
    }
    conn.close().await
}

/// The statements that took the server the most time since the last reset (from
/// `pg_stat_statements`): calls, mean and total milliseconds, and the text's start.
fn top_statements(cluster: &opesel_testkit::postgres::Cluster) -> serde_json::Value {
    let url = cluster.url("postgres");
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    let rows = rt.block_on(async {
        use sqlx::{Connection as _, Row as _};
        let mut conn = sqlx::PgConnection::connect(&url).await?;
        let rows = sqlx::query(
            "SELECT query, calls, mean_exec_time, total_exec_time FROM pg_stat_statements
             ORDER BY total_exec_time DESC LIMIT 10",
        )
        .fetch_all(&mut conn)
        .await?;
        conn.close().await?;
        rows.iter()
            .map(|r| -> sqlx::Result<serde_json::Value> {
                let text: String = r.try_get("query")?;
                let text: String = text.split_whitespace().collect::<Vec<_>>().join(" ");
                Ok(json!({
                    "calls": r.try_get::<i64, _>("calls")?,
                    "mean_ms": r.try_get::<f64, _>("mean_exec_time")?,
                    "total_ms": r.try_get::<f64, _>("total_exec_time")?,
                    "query": text.chars().take(120).collect::<String>(),
                }))
            })
            .collect::<sqlx::Result<Vec<_>>>()
    });
    match rows {
        Ok(rows) => json!(rows),
        Err(e) => json!(format!("not read: {e}")),
    }
}

/// `ALTER DATABASE name SET …` for each setting (the sessions opened afterwards take them).
fn set_database(cluster: &opesel_testkit::postgres::Cluster, name: &str, settings: &[&str]) {
    if settings.is_empty() {
        return;
    }
    let url = cluster.url("postgres");
    let rt = tokio::runtime::Runtime::new().expect("runtime");
    rt.block_on(async {
        use sqlx::Connection as _;
        let mut conn = sqlx::PgConnection::connect(&url).await?;
        for s in settings {
            sqlx::raw_sql(&format!("ALTER DATABASE {name} SET {s}"))
                .execute(&mut conn)
                .await?;
        }
        conn.close().await
    })
    .expect("database settings");
}

fn main() {
    let jobs: usize = std::env::var("JOBS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(4000);
    // RUNS=http,direct runs only those (for profiling one of them).
    let selected: Vec<String> = std::env::var("RUNS")
        .map(|v| v.split(',').map(str::to_owned).collect())
        .unwrap_or_default();
    let grouped = Config::default().max_write_batch;
    let nice = opesel_server::runtime::DEFAULT_REQUEST_THREAD_NICE;
    let wants = |name: &str| selected.is_empty() || selected.iter().any(|s| s == name);
    let statements = std::env::var("STATEMENTS").is_ok_and(|v| v == "1");
    let pg_runs = [
        "pg_direct",
        "pg_http",
        "pg_http_unbatched",
        "pg_http_flush_claims",
        "pg_http_two_replicas",
        "pg_http_commit_delay",
        "pg_http_async_commit",
    ];
    let cluster = if pg_runs.iter().any(|r| wants(r)) {
        Some(postgres_cluster(statements))
    } else {
        None
    };
    let mut runs = serde_json::Map::new();
    let commit_delay: &[&str] = &["commit_delay = 1000", "commit_siblings = 4"];
    let async_commit: &[&str] = &["synchronous_commit = off"];
    // (name, over HTTP, max_write_batch, nice, on PostgreSQL, replicas, database settings)
    let flushed = (
        "pg_http_flush_claims",
        true,
        grouped,
        nice,
        true,
        1,
        &[][..],
    );
    for (name, http, batch, nice, pg, replicas, settings) in [
        ("direct_unbatched", false, 1, nice, false, 1, &[][..]),
        ("direct", false, grouped, nice, false, 1, &[]),
        ("http_unbatched", true, 1, nice, false, 1, &[]),
        ("http_same_priority", true, grouped, 0, false, 1, &[]),
        ("http", true, grouped, nice, false, 1, &[]),
        (WARM_UP, true, grouped, nice, true, 1, &[]),
        ("pg_direct", false, grouped, nice, true, 1, &[]),
        ("pg_http", true, grouped, nice, true, 1, &[]),
        ("pg_http_unbatched", true, 1, nice, true, 1, &[]),
        flushed,
        ("pg_http_two_replicas", true, grouped, nice, true, 2, &[]),
        (
            "pg_http_commit_delay",
            true,
            grouped,
            nice,
            true,
            1,
            commit_delay,
        ),
        (
            "pg_http_async_commit",
            true,
            grouped,
            nice,
            true,
            1,
            async_commit,
        ),
    ] {
        let flush_claims = name == flushed.0;
        let warm_up = name == WARM_UP;
        if !(wants(name) || warm_up && pg_runs.iter().any(|r| wants(r))) {
            continue;
        }
        let database = match (&cluster, pg) {
            (_, false) => None,
            (Some(Ok(cluster)), true) => {
                let db = cluster.create_database().expect("a database");
                set_database(cluster, db.name(), settings);
                Some(db)
            }
            (_, true) => continue,
        };
        // A runtime per run, as `opesel server` builds it: the store opens on this thread
        // (inside block_on), the request threads and the clients run `nice` steps below.
        let rt = opesel_server::runtime::request_runtime(nice).expect("runtime");
        let r = rt.block_on(async {
            let dir = tempfile::tempdir().expect("tempdir");
            let db = match &database {
                Some(d) => Db::Postgres(d.url()),
                None => Db::Sqlite(dir.path()),
            };
            let c = setup(
                &db,
                if warm_up { jobs / 4 } else { jobs },
                batch,
                flush_claims,
            )
            .await;
            let mut all = vec![c];
            for _ in 1..replicas {
                all.push(open(&db, batch, flush_claims).await);
            }
            let server = match (&cluster, pg) {
                (Some(Ok(cluster)), true) => Some(cluster),
                _ => None,
            };
            if let (Some(cluster), true) = (server, statements) {
                admin_sql_in(cluster, &["SELECT pg_stat_statements_reset()"])
                    .await
                    .expect("reset");
            }
            let pg_cpu = server.and_then(postgres_cpu_seconds);
            let mut r = if http {
                run_http(all.clone()).await
            } else {
                run_direct(all[0].clone()).await
            };
            r.postgres_cpu_seconds = server
                .and_then(postgres_cpu_seconds)
                .zip(pg_cpu)
                .map(|(after, before)| after - before);
            for c in all {
                let _ = c.close_store().await;
            }
            r
        });
        // The AM jobs, then the one FQE job the gate (alpha = 1) enqueues.
        if warm_up {
            continue;
        }
        assert_eq!(r.jobs, jobs + 1, "{name}");
        let mut row = summary(r);
        if let (Some(Ok(cluster)), true, true) = (&cluster, pg, statements) {
            row["statements"] = top_statements(cluster);
        }
        runs.insert(name.into(), row);
    }
    let rate = |k: &str| {
        runs.get(k)
            .and_then(|r| r["jobs_per_second"].as_f64())
            .unwrap_or(f64::NAN)
    };
    let out = json!({
        "bench": "claim_throughput",
        "clients": CLIENTS,
        "synchronous": "FULL",
        "max_write_batch": grouped,
        "runs": runs,
        "direct_group_commit_over_unbatched": rate("direct") / rate("direct_unbatched"),
        "http_group_commit_over_unbatched": rate("http") / rate("http_unbatched"),
        "http_over_direct": rate("http") / rate("direct"),
        "http_request_threads_below_writer_over_same_priority":
            rate("http") / rate("http_same_priority"),
        "request_thread_nice": nice,
        "target_jobs_per_second": 2000,
        "pg_http_over_sqlite_http": rate("pg_http") / rate("http"),
        "pg_two_replicas_over_one": rate("pg_http_two_replicas") / rate("pg_http"),
        "pg_group_commit_over_unbatched": rate("pg_http") / rate("pg_http_unbatched"),
        "pg_flush_claims_over_pg_http": rate("pg_http_flush_claims") / rate("pg_http"),
        "pg_commit_delay_over_pg_http": rate("pg_http_commit_delay") / rate("pg_http"),
        "pg_async_commit_over_pg_http": rate("pg_http_async_commit") / rate("pg_http"),
        "postgres": match &cluster {
            None => json!("not run"),
            Some(Ok(_)) => json!("a throwaway cluster on loopback, fsync on, synchronous_commit on"),
            Some(Err(e)) => json!(format!("left out: {e}")),
        },
        "load_average_1m": measure::load_average(),
    });
    println!("{}", serde_json::to_string_pretty(&out).unwrap_or_default());
}
