//! The whole service in one test process: a coordinator on a fresh SQLite file and two workers
//! with the real kernels, talking HTTP on 127.0.0.1, run a small tabular study. Checked: the
//! gate kept the α best by stage 1 and exactly α FQE jobs ran, the chosen policy is the
//! stage-2 argmax among the kept, the metrics agree with the candidates' scores, and every
//! score carries its interval (and P(best) its paired replicates).

use std::sync::Arc;
use std::time::Duration;

use opesel_protocol::jobs::{JobKind, JobState};
use opesel_protocol::studies::{Estimator, Stage, Stage1, StudyState};
use opesel_protocol::uncertainty::{GateRule, SelectionRule, UncertaintyMethod};
use opesel_server::Config;
use opesel_worker::kinds::OpeRunner;
use opesel_worker::{Worker, WorkerConfig, WorkerError};

use opesel_protocol::datasets::DatasetInfo;
use opesel_testkit::client::Api;
use opesel_testkit::fixtures::{sim, tabular_spec};
use opesel_testkit::serve::{any_port, Served};

/// A coordinator on a fresh SQLite file and two workers with the real kernels, on loopback.
struct Service {
    _dir: tempfile::TempDir,
    api: Api,
    stop_tx: tokio::sync::watch::Sender<bool>,
    server: Served,
    workers: Vec<tokio::task::JoinHandle<Result<opesel_worker::StatsSnapshot, WorkerError>>>,
    stats: Vec<Arc<opesel_worker::WorkerStats>>,
}

impl Service {
    async fn start() -> Self {
        let dir = tempfile::tempdir().unwrap();
        let token = "e2e-token";
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let stop = |mut rx: tokio::sync::watch::Receiver<bool>| async move {
            let _ = rx.wait_for(|s| *s).await;
        };
        let config = Config {
            tokens: vec![token.into()],
            ..Config::default()
        };
        let server = Served::open(&dir.path().join("opesel.db"), config, any_port()).await;
        let url = server.url();
        let mut workers = Vec::new();
        let mut stats = Vec::new();
        for i in 0..2 {
            let mut wc = WorkerConfig::new(&url, token, dir.path().join(format!("cache-{i}")));
            wc.concurrency = 1;
            wc.worker_id = format!("w{i}");
            let w = Worker::new(wc, Arc::new(OpeRunner::new())).unwrap();
            stats.push(w.stats());
            let s = stop(stop_rx.clone());
            workers.push(tokio::spawn(async move { w.run(s).await }));
        }
        Service {
            _dir: dir,
            api: Api::new(&url, token),
            stop_tx,
            server,
            workers,
            stats,
        }
    }

    /// Simulated datasets of 400 episodes (seeds 1 and 2), once the coordinator answers.
    async fn datasets(&self) -> (DatasetInfo, DatasetInfo) {
        // The coordinator opens its DB in the spawned task: retry the first request briefly.
        let mut train = None;
        for _ in 0..50 {
            if let Ok(d) = self.api.simulate(&sim(400, 1)).await {
                train = Some(d);
                break;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        let train = train.expect("coordinator up");
        (train, self.api.simulate(&sim(400, 2)).await.unwrap())
    }

    /// Stops everything; returns each worker's kernel runs.
    async fn stop(self) -> Vec<u64> {
        let _ = self.stop_tx.send(true);
        for w in self.workers {
            w.await.unwrap().unwrap();
        }
        self.server.stop().await;
        self.stats
            .iter()
            .map(|s| s.snapshot().kernel_runs)
            .collect()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_workers_run_a_two_stage_study_to_a_consistent_report() {
    let service = Service::start().await;
    let api = &service.api;
    let (train, val) = service.datasets().await;
    let (k, alpha) = (12u32, 4u32);
    let spec = tabular_spec(&train, &val, k, Stage1::Wis, alpha);
    let created = api.submit(&spec).await.unwrap();
    let status = api.wait(created.id, Duration::from_secs(120)).await;
    assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);

    // Every job finished; stage 2 has exactly α jobs, all completed.
    assert!(status
        .jobs_by_state
        .keys()
        .all(|s| *s == JobState::Completed));
    let stage2 = status
        .stages
        .iter()
        .find(|s| s.stage == Stage::Stage2)
        .expect("a stage-2 entry");
    assert_eq!(stage2.total, alpha);
    assert_eq!(stage2.by_state.get(&JobState::Completed), Some(&alpha));

    let report = api.report(created.id).await.unwrap();
    assert_eq!(report.candidates.len(), k as usize);
    let fqe_scored: Vec<u32> = report
        .candidates
        .iter()
        .filter(|c| c.scores.contains_key(&Estimator::Fqe))
        .map(|c| c.candidate)
        .collect();
    assert_eq!(fqe_scored.len(), alpha as usize, "exactly α FQE scores");
    assert_eq!(report.compute.stage2_candidates, alpha);
    assert_eq!(report.compute.stage2_jobs_avoided, k - alpha);
    assert!(report
        .compute
        .cpu_seconds_by_kind
        .contains_key(&JobKind::Fqe));

    // The gate kept the α best by WIS (ties → lower index) and only they got FQE.
    let wis: Vec<f64> = report
        .candidates
        .iter()
        .map(|c| c.scores[&Estimator::Wis])
        .collect();
    let mut order: Vec<u32> = (0..k).collect();
    order.sort_by(|&a, &b| wis[b as usize].total_cmp(&wis[a as usize]).then(a.cmp(&b)));
    let gate = report.gate.as_ref().expect("gate decision");
    assert_eq!(gate.kept, order[..alpha as usize]);
    let mut kept_sorted = gate.kept.clone();
    kept_sorted.sort();
    assert_eq!(kept_sorted, fqe_scored);

    // The chosen policy is the FQE argmax among the kept (ties → lower index).
    let fqe = |c: u32| report.candidates[c as usize].scores[&Estimator::Fqe];
    let best = gate
        .kept
        .iter()
        .copied()
        .reduce(|a, b| {
            if fqe(b) > fqe(a) || (fqe(b) == fqe(a) && b < a) {
                b
            } else {
                a
            }
        })
        .unwrap();
    let chosen = report.chosen.as_ref().expect("a chosen policy");
    assert_eq!(chosen.candidate, best);
    assert_eq!(chosen.stage2_score, fqe(best));

    // Metrics: Spearman of WIS over all K and the regret of the choice, from the scores.
    let truth: Vec<f64> = report
        .candidates
        .iter()
        .map(|c| c.true_value.expect("ground truth"))
        .collect();
    let max_true = truth.iter().copied().fold(f64::MIN, f64::max);
    let regret = report.chosen_regret.expect("chosen regret");
    assert!((regret - (max_true - truth[best as usize])).abs() < 1e-12);
    let wis_m = report
        .estimators
        .iter()
        .find(|m| m.estimator == Estimator::Wis)
        .expect("WIS metrics");
    assert_eq!(wis_m.scored, k);
    let rho = ope::metrics::spearman(&truth, &wis).unwrap();
    assert!((wis_m.spearman.unwrap() - rho).abs() < 1e-9);
    let fqe_m = report
        .estimators
        .iter()
        .find(|m| m.estimator == Estimator::Fqe)
        .expect("FQE metrics");
    assert_eq!(fqe_m.scored, alpha);

    // Every score carries the uncertainty its job computed: WIS an episode bootstrap with
    // weight diagnostics, FQE the initial-state bootstrap; intervals at the spec's level.
    let level = spec.uncertainty.level;
    for c in &report.candidates {
        let u = &c.uncertainty[&Estimator::Wis];
        assert_eq!(u.method, UncertaintyMethod::EpisodeBootstrap);
        assert_eq!(u.level, level);
        assert!(u.lower <= u.upper && u.se >= 0.0, "{u:?}");
        assert!(u.replicates.is_empty(), "reports omit the replicates");
        let d = u.diagnostics.as_ref().expect("WIS diagnostics");
        assert_eq!(d.episodes, 400);
        assert!(
            d.ess > 0.0 && d.ess <= f64::from(d.nonzero_episodes) + 1e-9,
            "{d:?}"
        );
        assert!((d.ess_fraction - d.ess / 400.0).abs() < 1e-12);
        assert!((0.0..=1.0).contains(&d.support) && (0.0..=1.0).contains(&d.max_weight_share));
        if let Some(u) = c.uncertainty.get(&Estimator::Fqe) {
            assert_eq!(u.method, UncertaintyMethod::InitialStateBootstrap);
            assert!(u.lower <= u.upper);
        }
    }
    // P(best) over the paired WIS replicates is a distribution over the K candidates, and
    // each rank interval holds a rank in 1..=K.
    let p_best: f64 = report
        .candidates
        .iter()
        .map(|c| c.ranking[&Estimator::Wis].p_best)
        .sum();
    assert!((p_best - 1.0).abs() < 1e-9, "{p_best}");
    for c in &report.candidates {
        let r = &c.ranking[&Estimator::Wis];
        assert!(1 <= r.rank_lower && r.rank_lower <= r.rank_upper && r.rank_upper <= k);
    }
    // The gate and the choice say which rule decided, and why.
    assert_eq!(gate.rule, GateRule::TopAlpha);
    assert_eq!(
        (gate.lower.len(), gate.upper.len()),
        (k as usize, k as usize)
    );
    assert!(gate.reason.as_deref().unwrap().starts_with("top_alpha"));
    assert_eq!(chosen.rule, SelectionRule::Argmax);

    // No kernel ran twice for one job.
    let runs = service.stop().await;
    let total_jobs: u32 = status.jobs_by_state.values().sum();
    assert_eq!(runs.iter().sum::<u64>(), total_jobs as u64, "{runs:?}");
}

/// FQE refits on real workers: the gate plans B refit jobs per kept candidate, the workers fit
/// FQE on each resample, and the report's refit intervals (wider than the initial-state
/// bootstrap, which holds the fit fixed) are what `lower_bound` chose by.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn refits_run_on_real_workers_and_give_the_fqe_interval() {
    let service = Service::start().await;
    let api = &service.api;
    let (train, val) = service.datasets().await;
    let (k, alpha, refits) = (6u32, 2u32, 10u32);
    let mut spec = tabular_spec(&train, &val, k, Stage1::Wis, alpha);
    spec.uncertainty.fqe_refits = refits;
    spec.selection.rule = SelectionRule::LowerBound;
    let created = api.submit(&spec).await.unwrap();
    let status = api.wait(created.id, Duration::from_secs(120)).await;
    assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);
    let stage2 = status
        .stages
        .iter()
        .find(|s| s.stage == Stage::Stage2)
        .expect("a stage-2 entry");
    assert_eq!(
        stage2.total,
        alpha + alpha * refits,
        "α FQE jobs and B refits of each"
    );

    let report = api.report(created.id).await.unwrap();
    let gate = report.gate.as_ref().expect("gate decision");
    for c in &report.candidates {
        let kept = gate.kept.contains(&c.candidate);
        assert_eq!(c.fqe_refit.is_some(), kept, "candidate {}", c.candidate);
        let Some(r) = &c.fqe_refit else { continue };
        assert_eq!(r.method, UncertaintyMethod::RefitBootstrap);
        assert!(r.lower <= r.upper && r.se > 0.0, "{r:?}");
        let fixed = &c.uncertainty[&Estimator::Fqe];
        assert_eq!(fixed.method, UncertaintyMethod::InitialStateBootstrap);
    }
    let chosen = report.chosen.as_ref().expect("a chosen policy");
    assert_eq!(chosen.rule, SelectionRule::LowerBound);
    let lower = |c: u32| {
        report.candidates[c as usize]
            .fqe_refit
            .as_ref()
            .unwrap()
            .lower
    };
    let best = gate
        .kept
        .iter()
        .copied()
        .map(lower)
        .fold(f64::MIN, f64::max);
    assert_eq!(
        lower(chosen.candidate),
        best,
        "chosen by the refit lower bound"
    );
    assert!(chosen.reason.as_deref().unwrap().contains("from 10 refits"));
    assert!(report
        .compute
        .cpu_seconds_by_kind
        .contains_key(&JobKind::FqeRefit));
    // FQE's P(best) and rank intervals are the refits', among the kept candidates, labelled.
    let mut p_best = 0.0;
    for c in &report.candidates {
        let r = c.ranking.get(&Estimator::Fqe);
        let Some(r) = r.filter(|_| gate.kept.contains(&c.candidate)) else {
            assert!(r.is_none(), "no FQE ranking for pruned {}", c.candidate);
            continue;
        };
        assert_eq!(
            (r.method, r.replicates, r.among),
            (UncertaintyMethod::RefitBootstrap, refits, alpha)
        );
        assert!(1 <= r.rank_lower && r.rank_lower <= r.rank_upper && r.rank_upper <= alpha);
        p_best += r.p_best;
    }
    assert!((p_best - 1.0).abs() < 1e-9, "{p_best}");
    // Compute counts the refits: each pruned candidate's FQE and B refits were avoided, and
    // the kept candidates' refits are stage-2 CPU.
    let c = &report.compute;
    assert_eq!(c.stage2_jobs_avoided, (k - alpha) * (1 + refits));
    let by = |kind| c.cpu_seconds_by_kind.get(&kind).copied().unwrap_or(0.0);
    let stage2 = by(JobKind::Fqe) + by(JobKind::FqeRefit);
    assert!((c.stage2_cpu_seconds - stage2).abs() < 1e-9, "{c:?}");
    let runs = service.stop().await;
    let total_jobs: u32 = status.jobs_by_state.values().sum();
    assert_eq!(runs.iter().sum::<u64>(), total_jobs as u64, "{runs:?}");
}

/// The tabular path on a discrete MDP that is not the sepsis simulator: a random 6-state,
/// 3-action MDP with a terminal goal (`ope::tabular::random_mdp`), uploaded as a dataset,
/// FQI candidates trained and every one scored by FQE (α = K). Each candidate's tabular FQE
/// score equals its exact value (dynamic programming on the true MDP) within 0.1 at 10,000
/// uniform-behaviour validation episodes (values span about −2 to 0; the unit test on the same
/// data size measures errors of 0.003–0.06).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_tabular_study_of_another_discrete_mdp_scores_its_exact_values() {
    use ope::policy::{TabularGreedyPolicy, TabularPolicy};
    use ope::tabular::random_mdp::RandomMdp;

    let service = Service::start().await;
    let api = &service.api;
    let mdp = RandomMdp::new(6, 3, 0.9, 11);
    let uniform = TabularPolicy::uniform(6, 3).unwrap();
    let upload = |episodes: usize, seed: u64| {
        let body: serde_json::Value =
            serde_json::from_slice(&mdp.sample(&uniform, episodes, 30, seed).to_json_vec())
                .unwrap();
        async move {
            for _ in 0..50 {
                if let Ok(v) = api.post_json("/v1/datasets", &body).await {
                    return serde_json::from_value::<DatasetInfo>(v).unwrap();
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            panic!("coordinator never took the dataset");
        }
    };
    let train = upload(2_000, 4).await;
    let val = upload(10_000, 5).await;
    assert_eq!((val.n_states, val.n_actions), (Some(6), 3));

    let k = 6u32;
    let mut spec = tabular_spec(&train, &val, k, Stage1::Wis, k);
    spec.ground_truth = false;
    spec.selection.horizon = 200;
    let created = api.submit(&spec).await.unwrap();
    let status = api.wait(created.id, Duration::from_secs(120)).await;
    assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);

    let report = api.report(created.id).await.unwrap();
    let mut values = Vec::new();
    for c in &report.candidates {
        let hash = c.policy.as_ref().expect("a trained policy");
        let bytes = api
            .http
            .get(format!("{}/v1/artifacts/{hash}", api.base))
            .bearer_auth(&api.token)
            .send()
            .await
            .unwrap()
            .bytes()
            .await
            .unwrap();
        let policy: TabularGreedyPolicy = serde_json::from_slice(&bytes).unwrap();
        assert_eq!(policy.actions.len(), 6, "one action per dataset state");
        let exact = mdp.value(&policy.actions).unwrap();
        let fqe = c.scores[&Estimator::Fqe];
        assert!(
            (fqe - exact).abs() < 0.1,
            "candidate {}: FQE {fqe}, exact {exact}",
            c.candidate
        );
        assert!(c.scores[&Estimator::Wis].is_finite());
        values.push(exact);
    }
    // The candidates differ, so matching each exact value is not one coincidence.
    let spread = values.iter().copied().fold(f64::MIN, f64::max)
        - values.iter().copied().fold(f64::MAX, f64::min);
    assert!(spread > 0.5, "{values:?}");
    service.stop().await;
}
