//! `/runs`: the archive's runs listed and filtered, one run with its events, its notes and tags, its
//! samples (CSV or columnar JSON over a span, downsampled), its MCAP, and runs compared.

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use serde_json::json;

use crate::AppState;
use crate::archive::{RunFilter, RunRecord};
use crate::error::{ApiError, ApiResult};
use crate::http::{Path, Query, Typed, list_limit};
use crate::openapi::{GainChange, RunList, RunWithEvents, SampleColumns};
use crate::status::RunStatus;
use crate::{download, mcap_export, series};

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct RunsQuery {
    muscle: Option<String>,
    /// `pi`, `pi_ff`, or `none` for open-loop runs.
    controller: Option<String>,
    reference: Option<String>,
    /// queued, running, completed, stopped, tripped, aborted or interrupted.
    #[param(value_type = Option<RunStatus>)]
    status: Option<String>,
    tag: Option<String>,
    text: Option<String>,
    from: Option<String>,
    to: Option<String>,
    rig: Option<String>,
    batch: Option<i64>,
    /// At most this many, newest first (1..=1000, default 50).
    #[param(minimum = 1, maximum = 1000)]
    limit: Option<i64>,
    /// Skip this many (default 0).
    #[param(minimum = 0)]
    offset: Option<i64>,
}

/// Longest notes a run keeps, characters.
pub const MAX_NOTES_CHARS: usize = 100_000;
/// Most tags a run has, and the longest tag, characters.
pub const MAX_TAGS: usize = 100;
pub const MAX_TAG_CHARS: usize = 100;

#[utoipa::path(
    get,
    path = "/runs",
    tag = "runs",
    params(RunsQuery),
    responses(
        (status = 200, description = "Matching runs, newest first", body = crate::openapi::RunList),
        (status = 400, description = "Query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "limit outside 1..=1000, offset negative, from/to that is not an RFC 3339 time or a date, or text with control characters", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json")
    )
)]
pub async fn list_runs(State(state): State<AppState>, Query(q): Query<RunsQuery>) -> ApiResult<Json<RunList>> {
    let limit = list_limit(q.limit)?;
    let offset = q.offset.unwrap_or(0);
    if offset < 0 {
        return Err(ApiError::invalid("offset must be ≥ 0", Some("offset".into())));
    }
    // An empty filter is no filter (as a form sends it); one that is not what it names would match
    // everything (`from=%` sorts before every time).
    let given = |v: Option<String>| v.filter(|v| !v.is_empty());
    let q = RunsQuery { from: given(q.from), to: given(q.to), text: given(q.text), ..q };
    for (name, value) in [("from", &q.from), ("to", &q.to)] {
        if let Some(value) = value
            && !crate::auth::routes::is_time(value)
        {
            let detail = format!("{name} must be an RFC 3339 time or a date (2026-12-16), not {value:?}");
            return Err(ApiError::invalid(detail, Some(name.into())));
        }
    }
    if q.text.as_deref().is_some_and(|t| t.chars().any(char::is_control)) {
        return Err(ApiError::invalid("text must not contain control characters", Some("text".into())));
    }
    let filter = RunFilter {
        muscle: q.muscle,
        controller: q.controller,
        reference: q.reference,
        status: q.status.map(|s| serde_json::from_value::<RunStatus>(json!(s))).transpose().map_err(|_| {
            ApiError::invalid(
                "status must be one of queued, running, completed, stopped, tripped, aborted, interrupted",
                Some("status".into()),
            )
        })?,
        tag: q.tag,
        text: q.text,
        from: q.from,
        to: q.to,
        rig: q.rig,
        batch_id: q.batch,
        limit,
        offset,
    };
    let (runs, total) = state.archive.runs(&filter).await?;
    Ok(Json(RunList { runs, total, limit, offset }))
}

pub(super) async fn run_or_404(state: &AppState, id: i64) -> ApiResult<crate::archive::RunRecord> {
    state.archive.run(id).await?.ok_or_else(|| ApiError::NotFound(format!("no run {id}")))
}

#[utoipa::path(
    get,
    path = "/runs/{id}",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The run and its events", body = crate::openapi::RunWithEvents),
        (status = 400, description = "Path id that is not an integer", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRun
    )
)]
pub async fn get_run(State(state): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<RunWithEvents>> {
    let run = run_or_404(&state, id).await?;
    let events = state.archive.events(id).await?;
    // Every live gain change the core acknowledged, in order: when (run time) and the gains after it.
    let gain_history = events
        .iter()
        .filter(|e| e["kind"] == "gains_applied")
        .map(|e| GainChange {
            t_s: e["body"]["t_s"].as_f64().unwrap_or(0.0),
            gains: e["body"]["gains"].clone(),
            before: e["body"]["before"].clone(),
        })
        .collect();
    Ok(Json(RunWithEvents { run, events, gain_history }))
}

#[utoipa::path(
    patch,
    path = "/runs/{id}",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    request_body(content = crate::openapi::RunPatch, content_type = "application/json"),
    responses(
        (status = 200, description = "The updated run", body = crate::archive::RunRecord),
        (status = 400, description = "Malformed JSON body, or not an object, or a path id that is not an integer", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Unknown field, or notes or tags out of bounds", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::BodySizeAndType,
        crate::http::NoSuchRun
    )
)]
pub async fn patch_run(
    State(state): State<AppState>,
    Path(id): Path<i64>,
    Typed(patch): Typed<crate::openapi::RunPatch>,
) -> ApiResult<Json<RunRecord>> {
    // null is no change, like an absent field.
    let notes = patch.notes.as_deref();
    if notes.is_some_and(|n| n.chars().count() > MAX_NOTES_CHARS) {
        let detail = format!("notes must be a string of at most {MAX_NOTES_CHARS} characters");
        return Err(ApiError::invalid(detail, Some("notes".into())));
    }
    let tags = patch.tags;
    let bad_tag = |t: &String| t.is_empty() || t.chars().count() > MAX_TAG_CHARS;
    if tags.as_ref().is_some_and(|tags| tags.len() > MAX_TAGS || tags.iter().any(bad_tag)) {
        let detail = format!("at most {MAX_TAGS} tags of 1 to {MAX_TAG_CHARS} characters");
        return Err(ApiError::invalid(detail, Some("tags".into())));
    }
    if !state.archive.update_notes_tags(id, notes, tags.as_deref()).await? {
        return Err(ApiError::NotFound(format!("no run {id}")));
    }
    Ok(Json(run_or_404(&state, id).await?))
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct SamplesQuery {
    /// `json` (default: columns) or `csv` (a header row, then one row per sample; streamed, any length).
    #[param(value_type = Option<crate::openapi::SampleFormat>)]
    format: Option<String>,
    /// Downsample to at most this many samples, keeping each time bucket's extremes of θ (4..=100000).
    /// Without it, JSON returns every sample of the span, at most 2,000,000 (422 past that).
    #[param(minimum = 4, maximum = 100000)]
    max_points: Option<usize>,
    /// Start of the span, seconds from the run's start (default: its start).
    from_s: Option<f64>,
    /// End of the span, seconds (default: its end); not before `from_s`.
    to_s: Option<f64>,
}

#[utoipa::path(
    get,
    path = "/runs/{id}/samples",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id"), SamplesQuery),
    responses(
        (status = 200, description = "The run's samples: columns as JSON, or CSV with a header row", content((crate::openapi::SampleColumns = "application/json"), (String = "text/csv"))),
        (status = 400, description = "Query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "max_points outside 4..=100000, from_s after to_s, unknown format, or a full-resolution JSON span of more than 2,000,000 samples", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged), or the run's archived samples are damaged (title `Archived data damaged`, said before the first byte)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRun
    )
)]
pub async fn get_samples(
    State(state): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<SamplesQuery>,
) -> ApiResult<Response> {
    let run = run_or_404(&state, id).await?;
    let span = download::Span { from_s: q.from_s.unwrap_or(f64::NEG_INFINITY), to_s: q.to_s.unwrap_or(f64::INFINITY) };
    if span.from_s.is_nan() || span.to_s.is_nan() || span.from_s > span.to_s {
        return Err(ApiError::invalid("from_s must not be after to_s", Some("from_s".into())));
    }
    let request = download::SamplesRequest { run_id: id, rate_hz: run.rate_hz, run_samples: run.sample_count, span };
    let csv = match q.format.as_deref() {
        None | Some("json") => false,
        Some("csv") => true,
        Some(other) => return Err(ApiError::invalid(format!("format {other:?}: json or csv"), Some("format".into()))),
    };
    if let Some(max) = q.max_points {
        if !(4..=download::MAX_POINTS).contains(&max) {
            return Err(ApiError::invalid(
                format!("max_points must be 4..={}", download::MAX_POINTS),
                Some("max_points".into()),
            ));
        }
        let (samples, in_span) = download::downsampled(&state.archive, &request, max).await?;
        if csv {
            let (tx, body) = download::channel_body();
            tokio::spawn(download::csv_of(samples, download::BodyWriter::new(tx)));
            return Ok(csv_response(id, body));
        }
        let series =
            series::SERIES.iter().map(|(name, f)| (name.to_string(), samples.iter().map(f).collect())).collect();
        // `total_samples` counts the span's samples before downsampling (all of the run's without a span).
        let body = SampleColumns {
            run_id: id,
            total_samples: in_span as u64,
            run_samples: run.sample_count as u64,
            returned: samples.len() as u64,
            series,
        };
        return Ok(Json(body).into_response());
    }
    // Full resolution as JSON: bounded by what the span holds (sample `seq` is at `seq / rate_hz`).
    let last_s = (run.sample_count.max(1) - 1) as f64 / run.rate_hz;
    let in_span = ((span.to_s.min(last_s) - span.from_s.max(0.0)) * run.rate_hz).floor() + 1.0;
    if !csv && in_span > download::MAX_JSON_SAMPLES as f64 {
        return Err(ApiError::Rejected {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            detail: format!(
                "the span holds about {in_span:.0} samples; JSON at full resolution returns at most {}: \
                 ask for max_points, a shorter span (from_s, to_s) or format=csv",
                download::MAX_JSON_SAMPLES
            ),
        });
    }
    // Damage the archive already shows is a problem document, never a 200 that breaks off.
    download::verify(&state.archive, &request).await?;
    let (tx, body) = download::channel_body();
    let out = download::BodyWriter::new(tx);
    let archive = state.archive.clone();
    if csv {
        tokio::spawn(download::csv(archive, request, out));
        return Ok(csv_response(id, body));
    }
    tokio::spawn(download::json_full(archive, request, out));
    Ok(([(header::CONTENT_TYPE, "application/json")], body).into_response())
}

fn csv_response(id: i64, body: axum::body::Body) -> Response {
    let disposition = format!("attachment; filename=\"run-{id}.csv\"");
    ([(header::CONTENT_TYPE, "text/csv".to_string()), (header::CONTENT_DISPOSITION, disposition)], body).into_response()
}

#[utoipa::path(
    get,
    path = "/runs/{id}/mcap",
    tag = "runs",
    params(("id" = i64, Path, description = "Run id")),
    responses(
        (status = 200, description = "The run as an MCAP file (streamed)", content_type = "application/octet-stream"),
        (status = 400, description = "Path id that is not an integer", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged), or the run's archived samples are damaged (title `Archived data damaged`, said before the first byte)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRun
    )
)]
pub async fn get_mcap(State(state): State<AppState>, Path(id): Path<i64>) -> ApiResult<Response> {
    let run = run_or_404(&state, id).await?;
    let events = state.archive.events(id).await?;
    // As for samples: a damaged run is refused before the first byte (the whole run is exported).
    state.archive.verify_chunks(id, i64::MIN, i64::MAX).await?;
    let (tx, body) = download::channel_body();
    let archive = state.archive.clone();
    tokio::task::spawn_blocking(move || {
        if let Err(e) = mcap_export::write_run(archive, run, events, download::BlockingBodyWriter::new(tx)) {
            tracing::warn!("MCAP export of run {id} ended early: {e:#}");
        }
    });
    let disposition = format!("attachment; filename=\"run-{id}.mcap\"");
    Ok((
        [(header::CONTENT_TYPE, "application/octet-stream".to_string()), (header::CONTENT_DISPOSITION, disposition)],
        body,
    )
        .into_response())
}

#[derive(Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
pub struct CompareQuery {
    /// 1 to 12 run ids, comma-separated.
    #[param(required = true, pattern = r"^[0-9]{1,18}(,[0-9]{1,18}){0,11}$")]
    runs: Option<String>,
    /// Points of the common time base (2..=20000, default 5000).
    #[param(minimum = 2, maximum = 20000)]
    max_points: Option<usize>,
}

/// Most points of a comparison's time base.
const MAX_COMPARE_POINTS: usize = 20_000;

#[utoipa::path(
    get,
    path = "/compare",
    tag = "runs",
    params(CompareQuery),
    responses(
        (status = 200, description = "The runs' series on a common time base, differences and metric deltas", body = series::Comparison),
        (status = 400, description = "Query string that does not parse", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 422, description = "runs missing, not ids, or not 1 to 12 of them; max_points outside 2..=20000", body = crate::http::Problem, content_type = "application/problem+json"),
        (status = 500, description = "Internal error (logged)", body = crate::http::Problem, content_type = "application/problem+json"),
        crate::http::NoSuchRun
    )
)]
pub async fn compare(
    State(state): State<AppState>,
    Query(q): Query<CompareQuery>,
) -> ApiResult<Json<series::Comparison>> {
    let list = q.runs.ok_or_else(|| ApiError::invalid("give runs=a,b,...", Some("runs".into())))?;
    let ids: Vec<i64> = list
        .split(',')
        .map(|s| {
            s.trim()
                .parse::<i64>()
                .map_err(|_| ApiError::invalid(format!("{s:?} is not a run id"), Some("runs".into())))
        })
        .collect::<Result<_, _>>()?;
    if !(1..=12).contains(&ids.len()) {
        return Err(ApiError::invalid("compare 1 to 12 runs", Some("runs".into())));
    }
    let max_points = q.max_points.unwrap_or(5000);
    if !(2..=MAX_COMPARE_POINTS).contains(&max_points) {
        return Err(ApiError::invalid(
            format!("max_points must be 2..={MAX_COMPARE_POINTS}"),
            Some("max_points".into()),
        ));
    }
    // Each run streams once through a resampler onto the common time base, so memory is the
    // answer's size, whatever the runs' lengths; a client that leaves cancels it between chunks.
    let mut runs = Vec::with_capacity(ids.len());
    for id in &ids {
        let run = run_or_404(&state, *id).await?;
        let span = state.archive.time_span(*id).await?;
        runs.push((run, span));
    }
    let usable: Vec<(f64, f64)> =
        runs.iter().filter_map(|(run, span)| span.filter(|s| s.1 > s.0).map(|s| (s.1, 1.0 / run.rate_hz))).collect();
    let t = series::time_base(&usable, max_points);
    let mut compared = Vec::with_capacity(runs.len());
    for (run, span) in runs {
        let mut columns = Vec::new();
        if span.is_some_and(|s| s.1 > s.0) {
            let mut resampler = series::Resampler::new(&t);
            let all = download::Span { from_s: f64::NEG_INFINITY, to_s: f64::INFINITY };
            let mut cursor = download::SpanCursor::new(&state.archive, run.id, run.rate_hz, all).await?;
            while let Some(chunk) = cursor.next().await? {
                chunk.iter().for_each(|s| resampler.push(s));
            }
            columns = resampler.finish();
        }
        compared.push(series::Compared { id: run.id, columns, metrics: run.metrics });
    }
    Ok(Json(series::compare(&compared, &t)))
}
