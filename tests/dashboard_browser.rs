//! The dashboard in a real browser: Debian's headless Chromium, driven over WebDriver
//! (chromedriver) against a real `opesel server` process and an `opesel worker` process running
//! a small tabular study.
//!
//! A wrong token shows the sign-in error and no data; the right one (typed, submitted with
//! Enter) opens the studies list; the study page's progress advances while the worker runs and
//! ends completed; its ranking rows equal the REST report; a figure opens as inline SVG; the
//! dataset and workers pages show what the API says; a second study is cancelled through the
//! confirmation dialog; an unknown study id shows the not-found page; the page stays within a
//! narrow screen's width. The browser's console is checked for errors on every page, and a
//! screenshot of each page is saved under `target/dashboard-screenshots/`.
//!
//! Without Chromium and chromedriver the test prints that it was skipped; with `CI=true` it
//! fails instead (`.ci/run` installs both).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder, Locator};
use serde_json::{json, Value};

use common::processes::{start_server, start_worker, Proc};
use common::{sim, tabular_spec, Api};
use opesel_protocol::studies::{Stage1, StudyState};

const TOKEN: &str = "dashboard-browser-token";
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
            start.elapsed() < Duration::from_secs(20),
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
            .at_most(Duration::from_secs(20))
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

    /// Fails on any console error or warning of the page, except failed requests whose
    /// message names one of `expected` (a status the page shows as a message, e.g. the 401 of a
    /// wrong token, which Chromium logs as a failed resource load).
    async fn assert_clean_console(&self, page: &str, expected: &[&str]) {
        let entries = self.console().await;
        let bad: Vec<&Value> = entries
            .iter()
            .filter(|e| matches!(e["level"].as_str(), Some("SEVERE") | Some("WARNING")))
            .filter(|e| {
                let msg = e["message"].as_str().unwrap_or("");
                let network = e["source"].as_str() == Some("network")
                    || msg.contains("Failed to load resource");
                !(network && expected.iter().any(|x| msg.contains(x)))
            })
            .collect();
        assert!(
            bad.is_empty(),
            "console errors on the {page} page: {bad:#?}"
        );
    }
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
    let (_server, url) = start_server(&dir.path().join("opesel.db"), TOKEN);
    let api = Api::new(&url, TOKEN);
    let train = api.simulate(&sim(300, 1)).await.unwrap();
    let val = api.simulate(&sim(300, 2)).await.unwrap();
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
    b.assert_clean_console("rejected sign-in", &["401"]).await;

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
    b.assert_clean_console("studies", &[]).await;

    // The study page, with the workers started only now so progress is seen advancing: the
    // first takes the training and stage-1 jobs only, so the study stops part way (the page
    // must show that without a reload); the second runs the rest.
    b.goto(&format!("/studies/{}", study.id)).await;
    b.wait_for("#progress").await;
    let done = async || {
        let live = b.text("#live").await;
        live.split_whitespace()
            .next()
            .and_then(|n| n.parse::<u64>().ok())
            .unwrap_or_else(|| panic!("progress line {live:?}"))
    };
    assert_eq!(done().await, 0);
    let stage1_kinds = ["--kinds", "train_candidates,fit_behavior,wis"];
    let _first = start_worker(
        &url,
        TOKEN,
        &dir.path().join("c1"),
        "stage1-worker",
        &stage1_kinds,
    );
    let start = Instant::now();
    let part_way = loop {
        let n = done().await;
        if n >= 3 {
            break n;
        }
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "stage 1 did not complete on the page ({n} jobs done)"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    assert_eq!(b.text("h1 .badge").await, "running");
    let stage1_row = b.text("#progress tr[data-stage=\"stage1\"]").await;
    assert!(stage1_row.contains("1 / 1"), "{stage1_row}");
    assert!(b.text("#gate").await.contains("3 best went on to stage 2"));
    b.screenshot("study-running").await;
    let _second = start_worker(&url, TOKEN, &dir.path().join("c2"), "browser-worker", &[]);
    let mut seen = vec![0, part_way];
    let start = Instant::now();
    loop {
        let n = done().await;
        if seen.last() != Some(&n) {
            seen.push(n);
        }
        let state = b.text("h1 .badge").await;
        if state == "completed" {
            break;
        }
        assert_eq!(state, "running");
        assert!(
            start.elapsed() < Duration::from_secs(120),
            "the study did not complete; progress seen {seen:?}"
        );
        tokio::time::sleep(Duration::from_millis(150)).await;
    }
    assert!(
        seen.windows(2).all(|w| w[0] < w[1]) && seen.len() >= 3,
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
        assert_eq!(cells[1], c.name);
        assert_eq!(cells[3], fixed4(c.scores.get(&wis).copied()), "{candidate}");
        assert_eq!(cells[4], fixed4(c.scores.get(&fqe).copied()), "{candidate}");
        assert_eq!(cells[5], if c.kept == Some(true) { "yes" } else { "no" });
        assert_eq!(cells[6], fixed4(c.true_value), "{candidate}");
        assert_eq!(cells[7], c.true_rank.unwrap().to_string(), "{candidate}");
    }
    let kept_rows = rows.iter().filter(|r| r.1[5] == "yes").count();
    assert_eq!(kept_rows, 3, "α = 3 were kept");
    // Sorting by true rank (a button in the header, so the keyboard can use it too).
    b.wait_for("#ranking button[data-key=\"true_rank\"]")
        .await
        .click()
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
    assert!(b.text("#gate").await.contains("3 best went on to stage 2"));

    // A figure opens as inline SVG with its points.
    let summary = b
        .wait_for("details[data-figure=\"scores_vs_truth.svg\"] summary")
        .await;
    summary.click().await.unwrap();
    b.wait_for("details[open] svg").await;
    let points = b
        .js("return document.querySelectorAll('details[open] svg circle.point').length")
        .await;
    assert!(points.as_u64().unwrap_or(0) >= 10, "points drawn: {points}");
    b.screenshot("study").await;
    b.assert_clean_console("study", &[]).await;

    // The validation dataset.
    b.goto(&format!("/datasets/{}", val.id)).await;
    let count = |s: String| s.replace(',', "").parse::<u64>().expect("a count");
    assert_eq!(count(b.text("#episodes").await), val.episodes);
    assert_eq!(count(b.text("#steps").await), val.steps);
    let actions = b
        .js("return document.querySelectorAll('#actions tbody tr').length")
        .await;
    assert_eq!(actions, val.n_actions);
    b.wait_for("#step-reward").await;
    b.screenshot("dataset").await;
    b.assert_clean_console("dataset", &[]).await;

    // The workers page names the worker and what its attempts cost.
    b.goto("/workers").await;
    let row = b.text("#workers tr[data-worker=\"browser-worker\"]").await;
    assert!(row.contains("browser-worker"), "{row}");
    let cpu: f64 = b
        .text("#workers tr[data-worker=\"browser-worker\"] td:nth-of-type(2)")
        .await
        .parse()
        .expect("CPU-seconds");
    assert!(cpu > 0.0, "{row}");
    b.screenshot("workers").await;
    b.assert_clean_console("workers", &[]).await;

    // A second study (no worker left to run it), cancelled through the confirmation dialog.
    drop(_first);
    drop(_second);
    let second = api.submit(&spec).await.unwrap();
    b.goto(&format!("/studies/{}", second.id)).await;
    b.wait_for("#cancel").await.click().await.unwrap();
    assert_eq!(
        b.js("return document.getElementById('cancel-dialog').open")
            .await,
        true
    );
    b.screenshot("cancel-dialog").await;
    // Keeping it running closes the dialog and changes nothing.
    b.wait_for("#keep-running").await.click().await.unwrap();
    assert_eq!(
        api.status(second.id).await.unwrap().state,
        StudyState::Running
    );
    b.wait_for("#cancel").await.click().await.unwrap();
    b.wait_for("#confirm-cancel").await.click().await.unwrap();
    let start = Instant::now();
    while b.text("h1 .badge").await != "cancelled" {
        assert!(start.elapsed() < Duration::from_secs(20), "not cancelled");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert_eq!(
        api.status(second.id).await.unwrap().state,
        StudyState::Cancelled
    );
    b.screenshot("study-cancelled").await;
    b.assert_clean_console("cancelled study", &[]).await;

    // Unknown ids show the not-found page (the API's 404 or 400 is the only logged failure).
    b.goto("/studies/00000000-0000-4000-8000-000000000000")
        .await;
    assert!(b.text("#not-found").await.contains("not found"));
    b.screenshot("not-found").await;
    b.assert_clean_console("unknown study", &["404"]).await;
    b.goto("/studies/not-a-study").await;
    assert!(b.text("#not-found").await.contains("Not found"));
    b.assert_clean_console("malformed study id", &["400"]).await;

    // A narrow screen: nothing wider than the viewport (tables scroll in their own box).
    b.client.set_window_size(390, 844).await.unwrap();
    b.goto(&format!("/studies/{}", study.id)).await;
    b.wait_for("#ranking").await;
    let overflow = b
        .js("return document.documentElement.scrollWidth - document.documentElement.clientWidth")
        .await;
    assert!(
        overflow.as_i64().unwrap_or(1) <= 0,
        "the page is wider than a narrow screen by {overflow} px"
    );
    b.screenshot("study-narrow").await;
    b.assert_clean_console("narrow study", &[]).await;

    // Signing out forgets the token.
    b.wait_for("#sign-out").await.click().await.unwrap();
    b.wait_for("#token").await;
    assert_eq!(
        b.js("return sessionStorage.getItem('opesel.token')").await,
        Value::Null
    );
    b.client.close().await.unwrap();
}
