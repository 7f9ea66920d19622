//! Undefined estimates on every backend: stored with their reason and no score, skipped by the
//! gate (stage 1) and by the choice (stage 2), listed by the report; the study completes.

use opesel_protocol::jobs::{JobResult, JobSpec, JobState, UndefinedEstimate};
use opesel_protocol::studies::{Estimator, StudyState};

use crate::backends::Harness;
use crate::conformance;
use crate::fixtures::{claim, completion, study};

/// Runs the fixture study to its end with AM scores `am`, where the AM estimate of each
/// candidate in `am_undefined` and the FQE estimate of each in `fqe_undefined` is undefined.
async fn run(h: &Harness, am: &[f64], am_undefined: &[u32], fqe_undefined: &[u32]) {
    while let Some(job) = claim(&h.c, "w").await {
        let mut req = completion(&job, am);
        let undefined = |what: &str| Some(UndefinedEstimate::new(format!("{what} diverged")));
        match &job.spec {
            JobSpec::Am(a) if am_undefined.contains(&a.candidate.candidate) => {
                req.result = JobResult::Am {
                    score: None,
                    uncertainty: None,
                    undefined: undefined("AM"),
                };
            }
            JobSpec::Fqe(f) if fqe_undefined.contains(&f.candidate.candidate) => {
                req.result = JobResult::Fqe {
                    score: None,
                    q_model: crate::fixtures::artifact("q-model"),
                    uncertainty: None,
                    undefined: undefined("FQE"),
                };
            }
            _ => {}
        }
        let done = h.c.complete(job.job_id, req).await.expect("complete");
        assert_eq!(done.state, JobState::Completed);
        // Completed at the first attempt: nothing failed, nothing is retried.
        let info = h.c.job_info(job.job_id).await.unwrap().unwrap();
        assert_eq!((info.state, info.attempts.len()), (JobState::Completed, 1));
    }
}

conformance! {
    // Stage 1: the best AM score's candidate (0) and another (2) are undefined; with α = 3
    // the gate keeps the three defined ones, best first, and lists 0 and 2 as undefined.
    async fn undefined_stage1_estimates_are_stored_and_skipped_by_the_gate(h: Harness) {
        let id = study(&h.c, 5, 3).await;
        run(&h, &[9.0, 0.4, 8.0, 0.2, 0.3], &[0, 2], &[]).await;
        let status = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);

        let inputs = h.c.report_inputs(id).await.unwrap().unwrap();
        let mut undefined = inputs.undefined.clone();
        undefined.sort_by_key(|u| u.0);
        assert_eq!(
            undefined,
            [
                (0, Estimator::Am, "AM diverged".to_string()),
                (2, Estimator::Am, "AM diverged".to_string())
            ]
        );
        assert!(inputs.scores.iter().all(|(c, e, _)| !(*e == Estimator::Am && (*c == 0 || *c == 2))));
        let gate = inputs.gate.clone().expect("gated");
        assert_eq!(gate.kept, [1, 4, 3]);
        assert!(gate.pruned.is_empty());
        assert_eq!(gate.undefined, [0, 2]);
        assert_eq!(gate.scores, [None, Some(0.4), None, Some(0.2), Some(0.3)]);
        // FQE scores the candidate's index: 4 is the best kept.
        assert_eq!(inputs.chosen.as_ref().map(|c| c.candidate), Some(4));

        let report = h.c.study_report(id).await.unwrap().unwrap();
        let listed: Vec<(u32, Estimator, &str)> = report
            .undefined
            .iter()
            .map(|u| (u.candidate, u.estimator, u.reason.as_str()))
            .collect();
        assert_eq!(listed, [(0, Estimator::Am, "AM diverged"), (2, Estimator::Am, "AM diverged")]);
        assert_eq!(report.undefined[0].name, "p0");
        assert_eq!(report.candidates[0].kept, Some(false));
    }

    // Stage 2: the best kept candidate's FQE is undefined; the choice goes to the next one
    // and says why; a study whose every candidate is undefined in stage 1 fails saying so.
    async fn undefined_stage2_estimates_are_never_chosen(h: Harness) {
        let id = study(&h.c, 4, 2).await;
        run(&h, &[0.1, 0.2, 0.3, 0.4], &[], &[3]).await;
        let status = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(status.state, StudyState::Completed, "{:?}", status.error);
        let report = h.c.study_report(id).await.unwrap().unwrap();
        let chosen = report.chosen.expect("chosen");
        assert_eq!(chosen.candidate, 2);
        assert!(chosen.reason.unwrap_or_default().contains("undefined"));
        assert_eq!(report.undefined.len(), 1);
        assert_eq!((report.undefined[0].candidate, report.undefined[0].estimator), (3, Estimator::Fqe));
        assert!(!report.candidates[3].scores.contains_key(&Estimator::Fqe));

        let id = study(&h.c, 2, 1).await;
        run(&h, &[0.1, 0.2], &[0, 1], &[]).await;
        let status = h.c.study_status(id).await.unwrap().unwrap();
        assert_eq!(status.state, StudyState::Failed);
        assert!(status.error.unwrap_or_default().contains("undefined"));
    }
}
