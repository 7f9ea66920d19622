//! Thin handlers of the dashboard's read-only views: a dataset's statistics, a study's
//! figures and the workers seen recently.

use axum::extract::{Path, RawQuery, State};
use axum::Json;

use opesel_protocol::views::{DatasetStats, StudyFigures, WorkerList};

use super::error::ApiError;
use super::handlers::{hash, query_pairs, study_id};
use super::AppState;
use crate::report;
use crate::views::figures;

/// The default window of `GET /v1/workers`: an hour.
const DEFAULT_WINDOW_MS: i64 = 3_600_000;
/// The longest window: a week.
const MAX_WINDOW_MS: i64 = 7 * 24 * 3_600_000;

pub(super) async fn dataset_stats(
    State(c): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<DatasetStats>, ApiError> {
    let id = hash("id", &id)?;
    c.dataset_stats(id.clone())
        .await?
        .map(|s| Json(DatasetStats::clone(&s)))
        .ok_or_else(|| ApiError::NotFound(format!("dataset {id} not found")))
}

pub(super) async fn study_figures(
    State(c): State<AppState>,
    Path(id): Path<String>,
) -> Result<Json<StudyFigures>, ApiError> {
    let id = study_id(&id)?;
    let inputs = c
        .report_inputs(id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("study {id} not found")))?;
    let stage2 = inputs.spec.selection.stage2;
    Ok(Json(figures::study_figures(
        &report::build(&inputs),
        stage2,
    )))
}

pub(super) async fn workers(
    State(c): State<AppState>,
    RawQuery(q): RawQuery,
) -> Result<Json<WorkerList>, ApiError> {
    let mut window = DEFAULT_WINDOW_MS;
    for (k, v) in query_pairs(q.as_deref()) {
        match k {
            "window_ms" => {
                window = v
                    .parse()
                    .ok()
                    .filter(|w| (1..=MAX_WINDOW_MS).contains(w))
                    .ok_or_else(|| {
                        ApiError::bad_param(
                            "window_ms",
                            format!("must be an integer in 1..={MAX_WINDOW_MS}"),
                        )
                    })?;
            }
            other => return Err(ApiError::bad_param(other, "unknown query parameter")),
        }
    }
    Ok(Json(c.workers(window).await?))
}
