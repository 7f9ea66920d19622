//! The dashboard in a real browser: Debian's headless Chromium, driven over WebDriver
//! (chromedriver) against a real `opesel server` process and `opesel worker` processes running
//! a small tabular study.
//!
//! A wrong token shows the sign-in error and no data; the right one (typed, submitted with
//! Enter) opens the studies list; the page's ETA is checked against known figures; the study
//! page's progress advances while the workers run and ends completed, and while stage 2 is held
//! part way (the test holds one of its jobs) its ETA cell shows a well-formed estimate bounded
//! by the time since it got under way, growing while nothing finishes; the workers page shows
//! what each worker runs (the test's held job, then a worker process stopped while leased a
//! job) and idle once done; the ranking rows equal the REST report; a figure opens as inline
//! SVG; the dataset page shows what the API says; a second study is cancelled through the
//! confirmation dialog; unknown study and dataset ids and unknown pages show the not-found page
//! (the API's unknown paths stay JSON); the page stays within a narrow screen's width. The
//! browser's console is checked on every page (nothing but the expected failed load of a
//! 401/404/400 the page shows as a message), and a screenshot of each page is saved under
//! `target/dashboard-screenshots/`. Every wait is for a condition, with generous limits.
//!
//! Without Chromium and chromedriver the test prints that it was skipped; with `CI=true` it
//! fails instead (`.ci/run` installs both).

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};

use opesel_protocol::studies::{Stage1, StudyState};
use opesel_testkit::client::Api;
use opesel_testkit::fixtures::tabular_spec;
use opesel_testkit::processes::{start_server, start_worker, Proc};

const TOKEN: &str = "dashboard-browser-token";
const ENTER: char = '\u{e007}';
const ESCAPE: char = '\u{e00c}';
const CHROMIUM_FLAGS: &[&str] = &[
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--window-size=1280,800",
];

fn which(tool: &str) -> Option<PathBuf> {
    std::env::var_os("PATH").and_then(|paths| {
        std::env::split_paths(&paths)
            .map(|d| d.join(tool))
            .find(|p| p.is_file())
    })
}

/// Chromium and chromedriver, or None after saying why the test does not run (a failure
/// under CI=true).
fn browser_tools() -> Option<(PathBuf, PathBuf)> {
    let chromium = which("chromium").or_else(|| which("chromium-browser"));
    let driver = which("chromedriver");
    match (chromium, driver) {
        (Some(c), Some(d)) => Some((c, d)),
        _ => {
            let msg = "dashboard browser test: chromium and chromedriver are not installed \
                       (apt-get install -y chromium chromium-driver)";
            if std::env::var("CI").is_ok_and(|v| v == "true") {
                panic!("{msg}");
            }
            println!("skipped: {msg}");
            None
        }
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

/// Starts chromedriver on a free port and waits until it answers.
async fn start_driver(driver: &Path) -> (Proc, String) {
    let port = free_port();
    let child = Command::new(driver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let proc = Proc(child);
    let url = format!("http://127.0.0.1:{port}");
    let http = reqwest::Client::new();
    let start = Instant::now();
    loop {
        if let Ok(r) = http.get(format!("{url}/status")).send().await {
            if r.status().is_success() {
                break;
            }
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "chromedriver did not start"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    (proc, url)
}

/// The browser session plus what the checks need: the driver URL (for the console log) and
/// where screenshots go.
struct Browser {
    client: Client,
    driver: String,
    base: String,
    shots: PathBuf,
    http: reqwest::Client,
}

impl Browser {
    async fn open(driver_url: &str, chromium: &Path, profile: &Path, base: &str) -> Browser {
        let mut args: Vec<String> = CHROMIUM_FLAGS.iter().map(|s| s.to_string()).collect();
        args.push(format!("--user-data-dir={}", profile.display()));
        let caps = json!({
            "browserName": "chrome",
            "goog:chromeOptions": { "binary": chromium, "args": args },
            "goog:loggingPrefs": { "browser": "ALL" },
        });
        let Value::Object(caps) = caps else {
            unreachable!()
        };
        let connector = hyper_util::client::legacy::connect::HttpConnector::new();
        let client = ClientBuilder::new(connector)
            .capabilities(caps)
            .connect(driver_url)
            .await
            .expect("a Chromium session");
        let shots = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .parent()
            .expect("the target directory")
            .join("dashboard-screenshots");
        std::fs::create_dir_all(&shots).unwrap();
        Browser {
            client,
            driver: driver_url.to_owned(),
            base: base.to_owned(),
            shots,
            http: reqwest::Client::new(),
        }
    }

    async fn goto(&self, path: &str) {
        self.client
            .goto(&format!("{}{path}", self.base))
            .await
            .unwrap_or_else(|e| panic!("open {path}: {e}"));
    }

    /// Waits for an element matching `css`.
    async fn wait_for(&self, css: &str) -> fantoccini::elements::Element {
        match self
            .client
            .wait()
            .at_most(Duration::from_secs(60))
            .for_element(Locator::Css(css))
            .await
        {
            Ok(e) => e,
            Err(e) => {
                let page = self
                    .client
                    .execute("return document.body.innerText", vec![])
                    .await
                    .unwrap_or_default();
                let console = self.console().await;
                panic!("no {css} on the page: {e}\npage: {page}\nconsole: {console:#?}")
            }
        }
    }

    /// The text of the element matching `css`, read again when the page redrew it between
    /// finding and reading (live pages replace their sections as they poll).
    async fn text(&self, css: &str) -> String {
        let mut tries = 0;
        loop {
            match self.wait_for(css).await.text().await {
                Ok(t) => return t,
                Err(e) if tries < 10 => {
                    tries += 1;
                    let _ = e;
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
                Err(e) => panic!("cannot read {css}: {e}"),
            }
        }
    }

    async fn js(&self, script: &str) -> Value {
        self.client
            .execute(script, vec![])
            .await
            .unwrap_or_else(|e| panic!("script failed: {e}\n{script}"))
    }

    async fn screenshot(&self, name: &str) {
        let png = self.client.screenshot().await.expect("a screenshot");
        assert!(png.starts_with(b"\x89PNG"), "{name} is a PNG");
        std::fs::write(self.shots.join(format!("{name}.png")), png).unwrap();
    }

    /// The console entries since the last call (chromedriver's log endpoint).
    async fn console(&self) -> Vec<Value> {
        let session = self
            .client
            .session_id()
            .await
            .unwrap()
            .expect("a session id");
        let v: Value = self
            .http
            .post(format!("{}/session/{session}/se/log", self.driver))
            .json(&json!({ "type": "browser" }))
            .send()
            .await
            .expect("the console log")
            .json()
            .await
            .expect("console log JSON");
        v["value"].as_array().cloned().unwrap_or_default()
    }

    /// Fails on any console error or warning of the page (a script error, a refused resource,
    /// a failed load), except the failed loads named in `expected`: `(path, status)` of a
    /// request whose answer the page shows as a message (the 401 of a wrong token, the 404 of
    /// an unknown study or page), which Chromium logs as a failed resource load.
    async fn assert_clean_console(&self, page: &str, expected: &[(&str, u16)]) {
        let entries = self.console().await;
        let expected: Vec<String> = expected
            .iter()
            .map(|(path, status)| {
                format!(
                    "{}{path} - Failed to load resource: the server responded with a status of {status} ",
                    self.base
                )
            })
            .collect();
        let bad: Vec<&Value> = entries
            .iter()
            .filter(|e| matches!(e["level"].as_str(), Some("SEVERE") | Some("WARNING")))
            .filter(|e| {
                let msg = e["message"].as_str().unwrap_or("");
                !(e["source"].as_str() == Some("network")
                    && expected.iter().any(|x| msg.starts_with(x.as_str())))
            })
            .collect();
        assert!(
            bad.is_empty(),
            "console errors on the {page} page: {bad:#?}"
        );
    }

    /// Everything checked on every page: a clean console (but for `expected` failed loads),
    /// no request to another origin, a name for every control a keyboard can reach, and
    /// nothing wider than the window.
    async fn check_page(&self, page: &str, expected: &[(&str, u16)]) {
        self.assert_clean_console(page, expected).await;
        let foreign = self
            .js(
                "return performance.getEntriesByType('resource').map(e => e.name)\
                 .filter(n => !n.startsWith(location.origin + '/'));",
            )
            .await;
        assert_eq!(
            foreign,
            json!([]),
            "third-party requests on the {page} page"
        );
        let unnamed = self
            .js("const named = (el) => [el.getAttribute('aria-label'), \
                   (el.getAttribute('aria-labelledby') || '').split(/\\s+/).filter(Boolean)\
                     .map(i => (document.getElementById(i) || {}).textContent || '').join(' '), \
                   el.labels ? Array.from(el.labels).map(l => l.textContent).join(' ') : '', \
                   el.textContent, el.getAttribute('title')].some(x => x && x.trim()); \
                 return Array.from(document.querySelectorAll(\
                   'a[href], button, input, select, textarea, summary, [tabindex]:not([tabindex=\"-1\"])'))\
                   .filter(el => !el.closest('[hidden]') && !el.closest('dialog:not([open])'))\
                   .filter(el => !named(el)).map(el => el.outerHTML.slice(0, 160));")
            .await;
        assert_eq!(
            unnamed,
            json!([]),
            "controls without a name on the {page} page"
        );
        let overflow = self
            .js("return document.documentElement.scrollWidth - document.documentElement.clientWidth")
            .await;
        assert!(
            overflow.as_i64().unwrap_or(1) <= 0,
            "the {page} page is wider than the window by {overflow} px"
        );
    }

    /// When the page (since it was opened) started each request to `path`, in ms.
    async fn request_times(&self, path: &str) -> Vec<f64> {
        let v = self
            .js(&format!(
                "return performance.getEntriesByType('resource')\
                 .filter(e => e.name === location.origin + {path:?}).map(e => e.startTime);"
            ))
            .await;
        serde_json::from_value(v).expect("request times")
    }
}

/// How long any one wait of the test may take: generous, since a loaded machine (two cores,
/// other builds running) is slow, never wrong.
const LIMIT: Duration = Duration::from_secs(300);

/// Polls `f` every 100 ms until it gives a value, for at most `limit`.
async fn within<T>(limit: Duration, mut f: impl AsyncFnMut() -> Option<T>) -> Option<T> {
    let start = Instant::now();
    loop {
        if let Some(v) = f().await {
            return Some(v);
        }
        if start.elapsed() > limit {
            return None;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Polls `f` until it gives a value; fails naming `what` after [`LIMIT`].
async fn wait_until<T>(what: &str, f: impl AsyncFnMut() -> Option<T>) -> T {
    within(LIMIT, f)
        .await
        .unwrap_or_else(|| panic!("timed out after {LIMIT:?} waiting until {what}"))
}

/// Sends `signal` (STOP, CONT) to a child process.
fn signal(proc: &Proc, signal: &str) {
    let status = Command::new("kill")
        .arg(format!("-{signal}"))
        .arg(proc.0.id().to_string())
        .status()
        .expect("kill runs");
    assert!(status.success(), "kill -{signal}");
}

/// When the coordinator last saw `worker` claim (Unix ms; 0 if never).
async fn last_seen(api: &Api, worker: &str) -> i64 {
    let workers = api.get_json("/v1/workers").await.unwrap();
    workers["workers"]
        .as_array()
        .and_then(|ws| ws.iter().find(|w| w["worker_id"] == worker))
        .and_then(|w| w["last_seen_at"].as_i64())
        .unwrap_or(0)
}

/// A job the test claims and holds as a worker would, its lease kept alive by a heartbeat
/// every few seconds until it is released.
struct Held {
    api: Api,
    job: Value,
    heartbeat: tokio::task::JoinHandle<()>,
}

impl Held {
    /// Claims a job of `kind` as `worker` (long-polling until one is ready).
    async fn claim(url: &str, worker: &str, kind: &str) -> Held {
        let api = Api::new(url, TOKEN);
        let job = wait_until(&format!("{worker} claims a {kind} job"), async || {
            let claim = api
                .post_json(
                    "/v1/jobs/claim",
                    &json!({ "worker_id": worker, "kinds": [kind], "wait_ms": 5000 }),
                )
                .await
                .unwrap();
            Some(claim["job"].clone()).filter(|j| !j.is_null())
        })
        .await;
        assert_eq!(job["kind"], kind, "{job}");
        let beat = Api::new(url, TOKEN);
        let path = format!("/v1/jobs/{}/heartbeat", job["job_id"]);
        let body = json!({ "attempt": job["attempt"], "lease_token": job["lease_token"] });
        let heartbeat = tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_secs(5)).await;
                let _ = beat.post_json(&path, &body).await;
            }
        });
        Held {
            api,
            job,
            heartbeat,
        }
    }

    /// Gives the job back (available to any worker at once).
    async fn release(&self) {
        self.heartbeat.abort();
        let released = self
            .api
            .post_json(
                &format!("/v1/jobs/{}/release", self.job["job_id"]),
                &json!({ "attempt": self.job["attempt"], "lease_token": self.job["lease_token"] }),
            )
            .await
            .unwrap();
        assert_eq!(released["state"], "available", "{released}");
    }
}

/// Seconds of an ETA as the page writes it (`42 s`, `3 min 5 s`, `2 h 46 min`), or None when
/// the text is anything else.
fn eta_seconds(text: &str) -> Option<u64> {
    let words: Vec<&str> = text.split(' ').collect();
    let n = |i: usize| words.get(i).and_then(|w| w.parse::<u64>().ok());
    match words[..] {
        [_, "s"] => n(0).filter(|s| *s < 60),
        [_, "min", _, "s"] => Some(n(0).filter(|m| *m < 60)? * 60 + n(2).filter(|s| *s < 60)?),
        [_, "h", _, "min"] => Some(n(0)? * 3600 + n(2).filter(|m| *m < 60)? * 60),
        _ => None,
    }
}

#[test]
fn eta_text_is_read_as_the_page_writes_it() {
    assert_eq!(eta_seconds("42 s"), Some(42));
    assert_eq!(eta_seconds("3 min 5 s"), Some(185));
    assert_eq!(eta_seconds("2 h 46 min"), Some(9960));
    for bad in [
        "",
        "—",
        "waiting",
        "done",
        "61 s",
        "-1 s",
        "1 min",
        "NaN s",
        "1 h 60 min",
    ] {
        assert_eq!(eta_seconds(bad), None, "{bad}");
    }
}

/// Fails unless consecutive requests were at least a second apart (a little timer slack).
fn assert_at_most_once_a_second(what: &str, times: &[f64]) {
    let gaps: Vec<f64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    assert!(
        gaps.iter().all(|g| *g >= 990.0),
        "{what} was requested more than once a second: gaps {gaps:?} ms"
    );
}

/// Rows of the ranking table as the page shows them: candidate and the text of each cell.
async fn ranking_rows(b: &Browser) -> Vec<(u32, Vec<String>)> {
    let v = b
        .js(
            "return Array.from(document.querySelectorAll('#ranking tbody tr')).map(tr => \
             [Number(tr.dataset.candidate), Array.from(tr.cells).map(td => td.textContent)]);",
        )
        .await;
    serde_json::from_value(v).expect("rows")
}

fn fixed4(v: Option<f64>) -> String {
    v.map_or("—".to_owned(), |x| format!("{x:.4}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_dashboard_in_headless_chromium() {
    let Some((chromium, driver)) = browser_tools() else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("server.log");
    let (_server, url) = start_server(&dir.path().join("opesel.db"), TOKEN, &log);
    let api = Api::new(&url, TOKEN);
    let (train, val) = api.train_and_validation(300).await.unwrap();
    let mut spec = tabular_spec(&train, &val, 10, Stage1::Wis, 3);
    spec.name = Some("dashboard study".into());
    let study = api.submit(&spec).await.unwrap();

    let (_driver, driver_url) = start_driver(&driver).await;
    let b = Browser::open(&driver_url, &chromium, &dir.path().join("profile"), &url).await;

    // A wrong token: the sign-in error and nothing else.
    b.goto("/").await;
    let input = b.wait_for("#token").await;
    input.send_keys("not-the-token\n").await.unwrap();
    let err = b.text("#sign-in-error").await;
    assert!(err.contains("rejected"), "{err}");
    let page = b
        .js("return document.getElementById('main').textContent")
        .await;
    let page = page.as_str().unwrap_or("");
    assert!(
        !page.contains("dashboard study") && !page.contains(&study.id.to_string()[..8]),
        "no data before sign-in: {page}"
    );
    assert_eq!(
        b.js("return document.querySelectorAll('table').length")
            .await,
        0
    );
    assert_eq!(
        b.js("return document.getElementById('nav').hidden").await,
        true
    );
    b.screenshot("sign-in-rejected").await;
    b.check_page("rejected sign-in", &[("/v1/studies?limit=1", 401)])
        .await;

    // The right token, typed and submitted from the keyboard: the studies list.
    let input = b.wait_for("#token").await;
    input.clear().await.unwrap();
    input.send_keys(&format!("{TOKEN}\n")).await.unwrap();
    b.wait_for("#studies").await;
    let listed = b.text("#studies tbody").await;
    assert!(listed.contains("dashboard study"), "{listed}");
    assert!(listed.contains("running"), "{listed}");
    let stored = b
        .js("return sessionStorage.getItem('opesel.token') !== null && localStorage.length === 0")
        .await;
    assert_eq!(stored, true, "the token is kept for the tab only");
    b.screenshot("studies").await;
    b.check_page("studies", &[]).await;

    // The ETA against known figures, computed by the page's own code with a given clock
    // (ms): jobs done, running and in all, and when each was seen.
    let etas = b
        .js("const E = new window.OpeselDashboard.Eta(); const d = window.OpeselDashboard.duration; \
             return [E.of('a', 0, 0, 3, 0), E.of('a', 0, 1, 3, 1000), E.of('a', 2, 1, 3, 11000), \
                     E.of('a', 2, 1, 3, 131000), E.of('a', 3, 0, 3, 140000), \
                     E.of('b', 5, 1, 10, 0), E.of('b', 6, 1, 10, 4000), E.of('b', 6, 1, 10, 8000), \
                     E.of('c', 0, 2, 10000, 0), E.of('c', 1, 2, 10000, 1000), \
                     E.of('d', 1, 1, 4, 0), E.of('d', 1, 1, 4, 5000), \
                     d(59.4), d(60), d(3600), d(NaN)];")
        .await;
    assert_eq!(
        etas,
        json!([
            "waiting",    // nothing done or running yet
            "—",          // first seen under way: no rate yet
            "5 s",        // 2 done in 10 s: 1 left at 0.2 per second
            "1 min 5 s",  // 2 done in 130 s: 1 left at 2/130 per second
            "done",       // all done
            "—",          // first seen part way (5 of 10)
            "16 s",       // 1 more in 4 s: 4 left
            "32 s",       // no more in 8 s: the rate halves
            "—",          // another stage, timed on its own
            "2 h 46 min", // 1 per second, 9,999 left
            "—",          // under way,
            "—",          // but nothing finished since: no rate
            "59 s",
            "1 min 0 s",
            "1 h 0 min",
            "—"
        ]),
        "the page's ETA against known figures"
    );

    // The study page, with the workers started only now so progress is seen advancing
    // without a reload. A first worker takes the training and stage-1 jobs only, so the study
    // stops part way. The test then holds one stage-2 job itself (claimed as a worker would)
    // while a second worker runs the other two, so stage 2 stays under way, 2 of 3 done, for as
    // long as the test needs; the ground truth waits for a third worker. Every wait is for a
    // condition, with generous limits: a loaded machine is slow, never wrong.
    let study_page = format!("/studies/{}", study.id);
    b.goto(&study_page).await;
    b.wait_for("#progress").await;
    let done = async || {
        let live = b.text("#live").await;
        live.split_whitespace()
            .next()
            .and_then(|n| n.parse::<u64>().ok())
            .unwrap_or_else(|| panic!("progress line {live:?}"))
    };
    let row = |stage: &str| format!("#progress tr[data-stage=\"{stage}\"]");
    let eta_of = |stage: &str| format!("#progress tr[data-stage=\"{stage}\"] td.eta");
    let running_in =
        |stage: &str| format!("#progress tr[data-stage=\"{stage}\"] td:nth-of-type(2)");
    assert_eq!(done().await, 0);
    assert_eq!(
        b.text(&eta_of("stage1")).await,
        "waiting",
        "nothing under way yet"
    );
    let stage1_kinds = ["--kinds", "train_candidates,fit_behavior,wis"];
    let stage1_worker = start_worker(
        &url,
        TOKEN,
        &dir.path().join("c1"),
        "stage1-worker",
        &stage1_kinds,
    );
    let part_way = wait_until("stage 1 completes on the page", async || {
        let n = done().await;
        (n >= 3).then_some(n)
    })
    .await;
    let mut seen = vec![0, part_way];
    assert_eq!(b.text("h1 .badge").await, "running");
    let stage1_row = b.text(&row("stage1")).await;
    assert!(stage1_row.contains("1 / 1"), "{stage1_row}");
    assert_eq!(b.text(&eta_of("stage1")).await, "done", "{stage1_row}");
    assert!(b.text("#gate").await.contains("3 best went on to stage 2"));
    // Stage 2's jobs are ready but no worker runs them.
    assert_eq!(b.text(&eta_of("stage2")).await, "waiting");
    b.screenshot("study-running").await;

    // One stage-2 job held by the test; the page sees stage 2 under way (its ETA's first
    // sighting) before any stage-2 job has finished.
    let mut held = Held::claim(&url, "held-by-test", "fqe").await;
    assert_eq!(held.job["study_id"], json!(study.id.to_string()));
    let claimed_at = Instant::now();
    wait_until("the page shows the held stage-2 job running", async || {
        (b.text(&running_in("stage2")).await == "1").then_some(())
    })
    .await;
    assert_eq!(b.text(&eta_of("stage2")).await, "—", "no rate known yet");
    let fqe_worker = start_worker(
        &url,
        TOKEN,
        &dir.path().join("c2"),
        "browser-worker",
        &["--kinds", "fqe"],
    );
    wait_until("stage 2 reaches 2 of 3 on the page", async || {
        b.text(&row("stage2")).await.contains("2 / 3").then_some(())
    })
    .await;
    let stage2_part = done().await;
    assert_eq!(stage2_part, part_way + 2);
    seen.push(stage2_part);
    assert_eq!(b.text("h1 .badge").await, "running");
    assert_eq!(b.text(&running_in("stage2")).await, "1");
    // The running stage's ETA: one job left at the rate seen since stage 2 got under way (two
    // jobs in the time since then), so about half that time, and never more than the time
    // since the test's claim.
    let eta_text = b.text(&eta_of("stage2")).await;
    let eta = eta_seconds(&eta_text)
        .unwrap_or_else(|| panic!("a well-formed ETA of a running stage: {eta_text:?}"));
    let bound = claimed_at.elapsed().as_secs_f64() / 2.0 + 0.5;
    assert!(
        eta >= 1 && eta as f64 <= bound,
        "ETA {eta_text:?} of 1 job left at 2 jobs since stage 2 got under way (at most {bound:.1} s)"
    );
    // Nothing finishes while the test holds its job: the rate falls and the estimate grows,
    // redrawn poll after poll.
    wait_until(
        "the running stage's ETA grows while nothing finishes",
        async || {
            let t = b.text(&eta_of("stage2")).await;
            let s = eta_seconds(&t).unwrap_or_else(|| panic!("a well-formed ETA: {t:?}"));
            (s > eta).then_some(())
        },
    )
    .await;
    b.screenshot("study-stage2-running").await;
    b.check_page("study, running", &[]).await;
    // The page polled the study at most once a second, and its report no more often.
    let status_path = format!("/v1/studies/{}", study.id);
    let polls = b.request_times(&status_path).await;
    assert!(polls.len() >= 3, "the page polled the study: {polls:?}");
    assert_at_most_once_a_second("the study's status", &polls);
    let reports = b.request_times(&format!("{status_path}/report")).await;
    assert!(
        reports.len() >= 2,
        "the report was read again as jobs finished"
    );
    assert_at_most_once_a_second("the study's report", &reports);
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]),
        "progress advances on the page without a reload: {seen:?}"
    );

    // The workers page, what each runs: the test's claim shows as held-by-test running that
    // stage-2 job, linked to its study; the worker that ran the other two is idle.
    b.goto("/workers").await;
    let running_cell = |w: &str| format!("#workers tr[data-worker=\"{w}\"] td:nth-of-type(1)");
    let runs = |text: &str, job: &Value| {
        text.contains("fqe")
            && text.contains(&format!(
                "(job {}, attempt {})",
                job["job_id"], job["attempt"]
            ))
    };
    let cell = b.text(&running_cell("held-by-test")).await;
    assert!(
        runs(&cell, &held.job),
        "held-by-test runs {}: {cell}",
        held.job
    );
    let link = b
        .wait_for("#workers tr[data-worker=\"held-by-test\"] a")
        .await;
    assert_eq!(link.attr("href").await.unwrap(), Some(study_page.clone()));
    wait_until("browser-worker shows idle after its jobs", async || {
        (b.text(&running_cell("browser-worker")).await == "idle").then_some(())
    })
    .await;
    b.check_page("workers, a job held", &[]).await;

    // A worker process seen running a job: stopped (SIGSTOP) while its claim long-polls, it is
    // leased the job the test releases and holds that lease, without running it, until it is
    // continued. Should its long-poll have ended just as it was stopped, the test takes the
    // job back and tries again.
    let mut leased = None;
    for _ in 0..3 {
        signal(&fqe_worker, "STOP");
        let job_id = held.job["job_id"].clone();
        held.release().await;
        let got = within(Duration::from_secs(15), async || {
            let workers = api.get_json("/v1/workers").await.ok()?;
            workers["workers"]
                .as_array()?
                .iter()
                .find(|w| w["worker_id"] == "browser-worker")?["running"]
                .as_array()?
                .iter()
                .find(|j| j["job_id"] == job_id)
                .cloned()
        })
        .await;
        if got.is_some() {
            leased = got;
            break;
        }
        held = Held::claim(&url, "held-by-test", "fqe").await;
        assert_eq!(held.job["job_id"], job_id, "the only stage-2 job left");
        let seen_at = last_seen(&api, "browser-worker").await;
        signal(&fqe_worker, "CONT");
        wait_until("the worker long-polls again", async || {
            (last_seen(&api, "browser-worker").await > seen_at).then_some(())
        })
        .await;
    }
    let leased = leased.expect("the stopped worker was leased the released job");
    wait_until(
        "the workers page shows browser-worker running the job",
        async || runs(&b.text(&running_cell("browser-worker")).await, &leased).then_some(()),
    )
    .await;
    wait_until("held-by-test shows idle after its release", async || {
        (b.text(&running_cell("held-by-test")).await == "idle").then_some(())
    })
    .await;
    b.screenshot("workers-running").await;
    b.check_page("workers, a worker running", &[]).await;
    signal(&fqe_worker, "CONT");
    wait_until(
        "browser-worker shows idle once its job finished",
        async || (b.text(&running_cell("browser-worker")).await == "idle").then_some(()),
    )
    .await;

    // Back on the study page: stage 2 done; the ground truth waits for the third worker, then
    // the study completes, progress advancing on the page without a reload.
    b.goto(&study_page).await;
    wait_until("stage 2 done on the page", async || {
        (b.text(&eta_of("stage2")).await == "done").then_some(())
    })
    .await;
    assert!(b.text(&row("stage2")).await.contains("3 / 3"));
    assert_eq!(b.text(&eta_of("truth")).await, "waiting");
    let mut seen = vec![done().await];
    assert_eq!(seen[0], part_way + 3);
    let truth_worker = start_worker(&url, TOKEN, &dir.path().join("c3"), "truth-worker", &[]);
    wait_until("the study completes on the page", async || {
        // The state first: the page draws the badge and the progress line in one go, so a
        // count read after "completed" is the final one.
        let state = b.text("h1 .badge").await;
        let n = done().await;
        if seen.last() != Some(&n) {
            seen.push(n);
        }
        assert!(
            state == "running" || state == "completed",
            "{state}; progress seen {seen:?}"
        );
        (state == "completed").then_some(())
    })
    .await;
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]) && seen.len() >= 2,
        "progress advances on the page without a reload: {seen:?}"
    );
    let status = api.status(study.id).await.unwrap();
    assert_eq!(status.state, StudyState::Completed);

    // The ranking table equals the REST report, row by row, best stage-2 score first.
    let report = api.report(study.id).await.unwrap();
    b.wait_for("#ranking").await;
    let rows = ranking_rows(&b).await;
    assert_eq!(rows.len(), report.candidates.len());
    let chosen = report.chosen.as_ref().expect("a chosen policy").candidate;
    assert_eq!(rows[0].0, chosen, "the chosen policy leads the table");
    assert!(rows[0].1[0].contains("chosen"));
    let fqe = opesel_protocol::studies::Estimator::Fqe;
    let wis = opesel_protocol::studies::Estimator::Wis;
    for (candidate, cells) in &rows {
        let c = &report.candidates[*candidate as usize];
        assert_eq!(cells[0].trim_end_matches("chosen"), candidate.to_string());
        assert_eq!(cells[1], c.name);
        let iteration = c
            .hyperparameters
            .as_ref()
            .expect("FQI candidates")
            .iteration;
        assert_eq!(cells[2], format!("tabular, iter {iteration}"));
        // A score cell: the score, then its interval when the report carries one.
        let score_cell = |e| {
            let iv = c.uncertainty.get(&e).map_or(String::new(), |u| {
                format!("{:.0} % [{:.4}, {:.4}]", u.level * 100.0, u.lower, u.upper)
            });
            format!("{}{iv}", fixed4(c.scores.get(&e).copied()))
        };
        assert!(
            c.uncertainty.contains_key(&wis),
            "every WIS score has its interval"
        );
        assert_eq!(cells[3], score_cell(wis), "{candidate}");
        assert_eq!(cells[4], score_cell(fqe), "{candidate}");
        assert_eq!(cells[5], if c.kept == Some(true) { "yes" } else { "no" });
        assert_eq!(cells[6], fixed4(c.true_value), "{candidate}");
        assert_eq!(cells[7], c.true_rank.unwrap().to_string(), "{candidate}");
    }
    let kept_rows = rows.iter().filter(|r| r.1[5] == "yes").count();
    assert_eq!(kept_rows, 3, "α = 3 were kept");
    // Sorting by true rank (a button in the header, so the keyboard can use it too).
    b.wait_for("#ranking button[data-key=\"true_rank\"]")
        .await
        .send_keys(&ENTER.to_string())
        .await
        .unwrap();
    let by_rank = ranking_rows(&b).await;
    let ranks: Vec<u32> = by_rank.iter().map(|r| r.1[7].parse().unwrap()).collect();
    let mut sorted = ranks.clone();
    sorted.sort();
    assert_eq!(ranks, sorted, "sorted by true rank");
    let saved = b.text("#saved").await;
    let expected_saved = report.compute.estimated_cpu_seconds_saved.unwrap();
    assert_eq!(saved, format!("{expected_saved:.1} CPU-s"));
    let spent = b.text("#spent").await;
    assert_eq!(
        spent,
        format!("{:.1} CPU-s", report.compute.cpu_seconds_total)
    );
    assert!(b.text("#gate").await.contains("3 best went on to stage 2"));

    // A figure opens as inline SVG with its points.
    let summary = b
        .wait_for("details[data-figure=\"scores_vs_truth.svg\"] summary")
        .await;
    summary.send_keys(&ENTER.to_string()).await.unwrap();
    b.wait_for("details[open] svg").await;
    let points = b
        .js("return document.querySelectorAll('details[open] svg circle.point').length")
        .await;
    assert!(points.as_u64().unwrap_or(0) >= 10, "points drawn: {points}");
    b.screenshot("study").await;
    b.check_page("study", &[]).await;

    // The validation dataset: its counts, histogram and reward summary as the API has them.
    b.goto(&format!("/datasets/{}", val.id)).await;
    let stats = api
        .get_json(&format!("/v1/datasets/{}/stats", val.id))
        .await
        .unwrap();
    let count = |s: String| s.replace(',', "").parse::<u64>().expect("a count");
    assert_eq!(count(b.text("#episodes").await), val.episodes);
    assert_eq!(count(b.text("#steps").await), val.steps);
    let actions = b
        .js(
            "return Array.from(document.querySelectorAll('#actions tbody tr'))\
             .map(tr => Number(tr.cells[1].textContent.replace(/,/g, '')));",
        )
        .await;
    assert_eq!(actions, stats["action_counts"]);
    let lengths = b
        .js(
            "return Array.from(document.querySelectorAll('#lengths tbody tr'))\
             .map(tr => Number(tr.cells[1].textContent.replace(/,/g, '')));",
        )
        .await;
    let bins: Vec<u64> = serde_json::from_value(lengths).unwrap();
    let histogram = stats["length_histogram"].as_array().unwrap();
    assert_eq!(bins.len(), histogram.len());
    assert_eq!(bins.iter().sum::<u64>(), val.episodes);
    let reward = b.text("#step-reward tbody tr").await;
    let r = &stats["step_reward"];
    let want = [
        count_text(r["count"].as_u64().unwrap()),
        fixed4(r["mean"].as_f64()),
        fixed4(r["min"].as_f64()),
        fixed4(r["max"].as_f64()),
    ];
    let cells: Vec<&str> = reward.split_whitespace().collect();
    assert_eq!(
        &cells[..4],
        &want.iter().map(String::as_str).collect::<Vec<_>>()[..]
    );
    assert_eq!(
        b.js("return document.querySelectorAll('svg.chart rect.bar').length")
            .await,
        json!(histogram.len() + stats["action_counts"].as_array().unwrap().len()),
        "a bar per length bin and per action"
    );
    b.screenshot("dataset").await;
    b.check_page("dataset", &[]).await;

    // A second study (no worker left to run it), one of its jobs held by a lease the test
    // takes, so the workers page has something running to show.
    drop(stage1_worker);
    drop(fqe_worker);
    drop(truth_worker);
    let second = api.submit(&spec).await.unwrap();
    let claim = api
        .post_json("/v1/jobs/claim", &json!({ "worker_id": "held-by-test" }))
        .await
        .unwrap();
    let held = &claim["job"];
    assert!(held["job_id"].is_i64(), "a job to hold: {claim}");

    // The workers page: what each runs, its CPU-seconds and last heartbeat.
    b.goto("/workers").await;
    let row = b.text("#workers tr[data-worker=\"browser-worker\"]").await;
    let cpu: f64 = b
        .text("#workers tr[data-worker=\"browser-worker\"] td:nth-of-type(2)")
        .await
        .parse()
        .expect("CPU-seconds");
    let workers = api.get_json("/v1/workers").await.unwrap();
    let listed = workers["workers"]
        .as_array()
        .unwrap()
        .iter()
        .find(|w| w["worker_id"] == "browser-worker")
        .expect("browser-worker in /v1/workers");
    assert!(cpu > 0.0, "{row}");
    assert_eq!(
        format!("{:.3}", listed["cpu_seconds"].as_f64().unwrap()),
        format!("{cpu:.3}")
    );
    let running = b
        .text("#workers tr[data-worker=\"held-by-test\"] td:nth-of-type(1)")
        .await;
    let kind = held["kind"].as_str().unwrap();
    assert!(
        running.contains(kind) && running.contains(&format!("job {}", held["job_id"])),
        "{running}"
    );
    let heartbeat = b
        .text("#workers tr[data-worker=\"held-by-test\"] td:nth-of-type(4)")
        .await;
    assert!(heartbeat.ends_with("s ago"), "{heartbeat}");
    // A job of a study links to it (jobs shared by studies name none).
    if let Some(of) = held["study_id"].as_str() {
        assert_eq!(of, second.id.to_string(), "study 1 has no job left");
        let link = b
            .wait_for("#workers tr[data-worker=\"held-by-test\"] a")
            .await;
        assert_eq!(
            link.attr("href").await.unwrap(),
            Some(format!("/studies/{of}"))
        );
    }
    b.screenshot("workers").await;
    b.check_page("workers", &[]).await;

    // The studies list, one a page: newest first, and the pager works from the keyboard.
    b.goto("/?per=1").await;
    let first_page = b.wait_for("#studies tbody a").await;
    assert_eq!(
        first_page.attr("href").await.unwrap(),
        Some(format!("/studies/{}", second.id)),
        "the newest study first"
    );
    assert!(b.text("#studies caption").await.contains("page 1 of 2"));
    assert_eq!(
        b.js("return document.querySelectorAll('#studies tbody tr').length")
            .await,
        1
    );
    b.check_page("studies, first page", &[]).await;
    b.wait_for("a[rel=\"next\"]")
        .await
        .send_keys(&ENTER.to_string())
        .await
        .unwrap();
    let oldest = json!(format!("/studies/{}", study.id));
    wait_until("page 2 shows the oldest study", async || {
        let href = b
            .js("const a = document.querySelector('#studies tbody a'); \
                 return a ? a.getAttribute('href') : null;")
            .await;
        (href == oldest).then_some(())
    })
    .await;
    assert!(b.text("#studies caption").await.contains("page 2 of 2"));
    assert!(b.text("a[rel=\"prev\"]").await.contains("Newer"));
    b.screenshot("studies-page-2").await;
    b.check_page("studies, second page", &[]).await;

    // The held job fails (to be retried): the study page counts it under its stage's failures,
    // as the API does.
    let failed = api
        .post_json(
            &format!("/v1/jobs/{}/fail", held["job_id"]),
            &json!({ "attempt": held["attempt"], "lease_token": held["lease_token"],
                     "message": "failed by the test", "retryable": true }),
        )
        .await;
    assert!(failed.is_ok(), "{failed:?}");
    b.goto(&format!("/studies/{}", second.id)).await;
    b.wait_for("#progress").await;
    let status = api.status(second.id).await.unwrap();
    let page_failed = b
        .js(
            "return Object.fromEntries(Array.from(document.querySelectorAll('#progress tbody tr'))\
             .map(tr => [tr.dataset.stage, Number(tr.cells[3].textContent)]));",
        )
        .await;
    let mut api_failed = serde_json::Map::new();
    for p in &status.stages {
        let by = serde_json::to_value(&p.by_state).unwrap();
        let n = by["retryable"].as_u64().unwrap_or(0) + by["dead"].as_u64().unwrap_or(0);
        api_failed.insert(
            serde_json::to_value(p.stage)
                .unwrap()
                .as_str()
                .unwrap()
                .to_owned(),
            json!(n),
        );
    }
    assert_eq!(page_failed, Value::Object(api_failed));
    let total: u64 = page_failed
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_u64().unwrap())
        .sum();
    assert_eq!(total, 1, "one failed job: {page_failed}");

    // The second study cancelled through the confirmation dialog, opened from the keyboard.
    let dialog_open = "return document.getElementById('cancel-dialog').open";
    b.wait_for("#cancel")
        .await
        .send_keys(&ENTER.to_string())
        .await
        .unwrap();
    assert_eq!(b.js(dialog_open).await, true);
    b.screenshot("cancel-dialog").await;
    // Escape closes it, and so does "Keep it running"; neither changes anything.
    b.wait_for("#keep-running")
        .await
        .send_keys(&ESCAPE.to_string())
        .await
        .unwrap();
    assert_eq!(b.js(dialog_open).await, false);
    b.wait_for("#cancel").await.click().await.unwrap();
    assert_eq!(b.js(dialog_open).await, true);
    b.wait_for("#keep-running").await.click().await.unwrap();
    assert_eq!(b.js(dialog_open).await, false);
    assert_eq!(
        api.status(second.id).await.unwrap().state,
        StudyState::Running
    );
    b.wait_for("#cancel").await.click().await.unwrap();
    b.wait_for("#confirm-cancel").await.click().await.unwrap();
    wait_until("the page shows the study cancelled", async || {
        (b.text("h1 .badge").await == "cancelled").then_some(())
    })
    .await;
    assert_eq!(
        api.status(second.id).await.unwrap().state,
        StudyState::Cancelled
    );
    assert_eq!(
        b.js("return document.querySelectorAll('#cancel').length")
            .await,
        0,
        "no cancel button on a cancelled study"
    );
    b.screenshot("study-cancelled").await;
    b.check_page("cancelled study", &[]).await;

    // Unknown ids and unknown pages show the not-found page, with nothing in the console but
    // the failed load of the API's (or the page's own) 404 or 400.
    let unknown_study = "/studies/00000000-0000-4000-8000-000000000000";
    b.goto(unknown_study).await;
    assert!(b.text("#not-found").await.contains("not found"));
    b.screenshot("not-found").await;
    b.check_page("unknown study", &[(&format!("/v1{unknown_study}"), 404)])
        .await;
    b.goto("/studies/not-a-study").await;
    assert!(b.text("#not-found").await.contains("Not found"));
    b.check_page("malformed study id", &[("/v1/studies/not-a-study", 400)])
        .await;
    let unknown_dataset = format!("/datasets/{}", "0".repeat(64));
    b.goto(&unknown_dataset).await;
    assert!(b.text("#not-found").await.contains("not found"));
    b.check_page(
        "unknown dataset",
        &[(&format!("/v1{unknown_dataset}"), 404)],
    )
    .await;
    for path in [
        "/nope",
        "/studies",
        "/studies/a/b",
        "/workers/x",
        "/datasets/",
    ] {
        b.goto(path).await;
        let text = b.text("#not-found").await;
        assert!(
            text.contains("Not found") && text.contains("There is no page at"),
            "{path}: {text}"
        );
        assert_eq!(b.js("return document.title").await, "Not found · opesel");
        b.check_page(&format!("unknown page {path}"), &[(path, 404)])
            .await;
    }
    b.screenshot("unknown-page").await;
    // The API's unknown paths keep the JSON error shape, even when a browser asks.
    let resp = b
        .http
        .get(format!("{url}/v1/nope"))
        .header("accept", "text/html")
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status(), reqwest::StatusCode::NOT_FOUND);
    let body: Value = resp.json().await.unwrap();
    assert_eq!(body["error"]["code"], "not_found", "{body}");

    // A narrow screen: every page fits its width (tables scroll in their own box).
    b.client.set_window_size(390, 844).await.unwrap();
    let dataset_page = format!("/datasets/{}", val.id);
    let narrow = [
        ("/", "#studies", "studies-narrow"),
        (study_page.as_str(), "#ranking", "study-narrow"),
        (dataset_page.as_str(), "#actions", "dataset-narrow"),
        ("/workers", "#workers", "workers-narrow"),
    ];
    for (path, ready, name) in narrow {
        b.goto(path).await;
        b.wait_for(ready).await;
        b.screenshot(name).await;
        b.check_page(name, &[]).await;
    }

    // Signing out forgets the token.
    b.wait_for("#sign-out").await.click().await.unwrap();
    b.wait_for("#token").await;
    assert_eq!(
        b.js("return sessionStorage.getItem('opesel.token')").await,
        Value::Null
    );
    b.screenshot("sign-in-narrow").await;
    b.check_page("sign-in, narrow", &[]).await;
    b.client.close().await.unwrap();

    // The server logged where the dashboard is, and never a token (right or wrong).
    let logged = std::fs::read_to_string(&log).unwrap();
    assert!(logged.contains(&format!("dashboard at {url}/")), "{logged}");
    assert!(!logged.contains(TOKEN) && !logged.contains("not-the-token"));
}

/// A count as the page writes it (thousands separated by commas).
fn count_text(n: u64) -> String {
    let digits = n.to_string();
    let mut out = String::new();
    for (i, ch) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(ch);
    }
    out
}

/// `opesel demo --serve` prints the dashboard's URL and where its token is (never the token),
/// keeps the token readable by this user only, and serves the dashboard over the finished
/// study until stopped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_demo_prints_the_dashboard_url_and_serves_it() {
    use std::io::{BufRead, BufReader};
    let dir = tempfile::tempdir().unwrap();
    let demo_dir = dir.path().join("demo");
    let mut child = Command::new(opesel_testkit::processes::bin())
        .args([
            "demo",
            "--approximator",
            "tabular",
            "--workers",
            "1",
            "--serve",
        ])
        .arg("--dir")
        .arg(&demo_dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("opesel demo starts");
    let stdout = child.stdout.take().unwrap();
    let _demo = Proc(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut printed = Vec::new();
    let start = Instant::now();
    while !printed
        .last()
        .is_some_and(|l: &String| l.starts_with("serving the dashboard at"))
    {
        let left = Duration::from_secs(180).saturating_sub(start.elapsed());
        match rx.recv_timeout(left) {
            Ok(line) => printed.push(line),
            Err(e) => panic!("the demo did not finish ({e}); it printed {printed:#?}"),
        }
    }
    let line = printed
        .iter()
        .find(|l| l.starts_with("dashboard: http://"))
        .unwrap_or_else(|| panic!("no dashboard line in {printed:#?}"));
    let url = line
        .split_whitespace()
        .nth(1)
        .expect("the URL")
        .trim_end_matches('/')
        .to_owned();
    let token_file = demo_dir.join("dashboard-token");
    assert!(line.contains(&token_file.display().to_string()), "{line}");
    let token = std::fs::read_to_string(&token_file).unwrap();
    let token = token.trim();
    assert!(!token.is_empty());
    assert!(
        !printed.iter().any(|l| l.contains(token)),
        "the token is never printed"
    );
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&token_file).unwrap().permissions().mode();
        assert_eq!(mode & 0o077, 0, "the token file is private: {mode:o}");
    }
    let http = reqwest::Client::new();
    let page = http.get(format!("{url}/")).send().await.unwrap();
    assert!(page.status().is_success());
    assert!(page.headers().contains_key("content-security-policy"));
    let api = Api::new(&url, token);
    let list = api.get_json("/v1/studies").await.unwrap();
    assert_eq!(list["total"], 1, "{list}");
    assert_eq!(list["studies"][0]["state"], "completed", "{list}");
}
