//! Routes: parse the request, call `service` / `episodes`, serialise. No logic beyond parsing.

use super::episodes::{self, CreateEpisode, EpisodeCreated, EpisodeInfo, StepOut, StepParams};
use super::error::ErrorEnvelope;
use super::service::{self, LocalizeParams, LocalizeResponse, PlanRequest, PlanResponse};
use super::viewer;
use super::{ApiError, AppState};
use crate::plan::PlanReport;
use axum::body::{Body, Bytes, HttpBody};
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Multipart, Path, Query, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::de::DeserializeOwned;
use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};
use utoipa::OpenApi;

type St = State<Arc<AppState>>;

#[derive(OpenApi)]
#[openapi(
    info(title = "vloc", description = "Visual localization by image retrieval and map-based navigation (the localization baseline of Rosano et al.)"),
    paths(healthz, readyz, metrics_route, openapi_json, localize, plan, create_episode, step_episode, get_episode, delete_episode,
          database, database_image),
    components(schemas(ErrorEnvelope, LocalizeResponse, PlanReport, PlanResponse, PlanRequest, CreateEpisode, EpisodeCreated, StepOut, EpisodeInfo))
)]
pub struct ApiDoc;

/// One map's API routes, its state applied (`/readyz` too unless the caller serves its own).
fn map_routes(state: Arc<AppState>, with_readyz: bool) -> Router {
    let mut r = Router::new()
        .route("/localize", post(localize))
        .route("/plan", post(plan))
        .route("/episodes", post(create_episode))
        .route("/episodes/{id}", get(get_episode).delete(delete_episode))
        .route("/episodes/{id}/step", post(step_episode))
        .route("/database", get(database))
        .route("/database/{id}/image", get(database_image));
    if with_readyz {
        r = r.route("/readyz", get(readyz));
    }
    r.route_layer(middleware::from_fn(track)).with_state(state)
}

/// The service of one map: its routes at the root, health, metrics, OpenAPI, the viewer.
pub fn router(state: Arc<AppState>) -> Router {
    let app = map_routes(state.clone(), true)
        .merge(
            Router::new()
                .route("/healthz", get(healthz))
                .route("/metrics", get(metrics_route))
                .route("/openapi.json", get(openapi_json))
                .route_layer(middleware::from_fn(track))
                .with_state(state.clone()),
        )
        .merge(viewer::router::<()>(state.viewer.clone()).route_layer(middleware::from_fn(track)));
    outer_layers(app, &state)
}

/// The service of several maps (`maps`): each map's routes under `/maps/{name}`, the default
/// map's also at the root (with the viewer), `GET /maps`, and one `/readyz` over all maps.
pub fn maps_router(maps: Arc<super::maps::Maps>) -> Router {
    let first = maps.entries[0].state.clone();
    let mut app = Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(maps_readyz))
        .route("/maps", get(list_maps))
        .route("/metrics", get(maps_metrics))
        .route("/openapi.json", get(openapi_json))
        .route_layer(middleware::from_fn(track))
        .with_state(maps.clone());
    for m in &maps.entries {
        app = app.nest(&format!("/maps/{}", m.name), map_routes(m.state.clone(), true));
    }
    if let Some(d) = maps.default_state() {
        app = app.merge(map_routes(d.clone(), false)).merge(viewer::router::<()>(d.viewer.clone()).route_layer(middleware::from_fn(track)));
    }
    outer_layers(app, &first)
}

/// What every request goes through, whatever the routes: body limit, read deadline, the
/// unread-body close, panics as 500, the request timeout, the instance header.
fn outer_layers(app: Router, state: &AppState) -> Router {
    let limit = state.cfg.body_limit;
    let instance = header::HeaderValue::from_str(&state.instance).unwrap_or_else(|_| header::HeaderValue::from_static("vloc"));
    let read_timeout = state.cfg.read_timeout;
    envelope_fallbacks(app)
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn(move |req, next| refuse_declared_oversize(limit, req, next)))
        .layer(middleware::from_fn(move |req, next| read_deadline(read_timeout, req, next)))
        .layer(middleware::from_fn(close_if_body_unread))
        .layer(tower_http::catch_panic::CatchPanicLayer::custom(|_| {
            ApiError::Internal("the request handler panicked (a bug: please report it)".into()).into_response()
        }))
        .layer(tower_http::timeout::TimeoutLayer::with_status_code(StatusCode::SERVICE_UNAVAILABLE, Duration::from_secs(120)))
        // Which replica answered (behind a balancer): its address and process id.
        .layer(middleware::map_response(move |mut r: Response| {
            let v = instance.clone();
            async move {
                r.headers_mut().insert(header::HeaderName::from_static("x-vloc-instance"), v);
                r
            }
        }))
}

/// Unknown routes and methods answer in the error envelope too.
pub(crate) fn envelope_fallbacks<S: Clone + Send + Sync + 'static>(r: Router<S>) -> Router<S> {
    r.fallback(|| async { ApiError::NotFound("no such route: see GET /openapi.json".into()) })
        .method_not_allowed_fallback(|| async { ApiError::MethodNotAllowed("method not allowed on this route".into()) })
}

/// Request counts and latency histograms per route.
async fn track(req: Request, next: Next) -> Response {
    let route = req.extensions().get::<MatchedPath>().map(|m| m.as_str().to_owned()).unwrap_or_else(|| "unmatched".into());
    let method = req.method().to_string();
    let t = Instant::now();
    let resp = next.run(req).await;
    let status = resp.status().as_u16().to_string();
    metrics::counter!("vloc_http_requests_total", "route" => route.clone(), "method" => method, "status" => status).increment(1);
    metrics::histogram!("vloc_http_request_duration_seconds", "route" => route).record(t.elapsed().as_secs_f64());
    resp
}

/// A request body that records whether it was read to its end.
struct EndTracked {
    inner: Body,
    done: Arc<AtomicBool>,
}

impl HttpBody for EndTracked {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<http_body::Frame<Bytes>, axum::Error>>> {
        let r = Pin::new(&mut self.inner).poll_frame(cx);
        if matches!(r, Poll::Ready(None)) {
            self.done.store(true, Ordering::Relaxed);
        }
        r
    }

    fn is_end_stream(&self) -> bool {
        let end = self.inner.is_end_stream();
        if end {
            self.done.store(true, Ordering::Relaxed);
        }
        end
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// A response sent before the request body was read (415 wrong type, 413 over the limit, 400 bad
/// query) leaves the rest of that body on the connection, so hyper closes it after the response.
/// Saying `Connection: close` tells the client so; otherwise a keep-alive client may send its next
/// request on the closing connection and get a reset instead of an answer (seen in the bad-input
/// test under load).
async fn close_if_body_unread(req: Request, next: Next) -> Response {
    let (parts, body) = req.into_parts();
    if body.is_end_stream() {
        return next.run(Request::from_parts(parts, body)).await;
    }
    let done = Arc::new(AtomicBool::new(false));
    let req = Request::from_parts(parts, Body::new(EndTracked { inner: body, done: done.clone() }));
    let mut resp = next.run(req).await;
    if !done.load(Ordering::Relaxed) {
        resp.headers_mut().insert(header::CONNECTION, header::HeaderValue::from_static("close"));
    }
    resp
}

/// A body whose `Content-Length` is over the limit is refused without being stored. The body
/// extractors would first buffer it up to the limit (16 MiB by default, about twice that at the
/// peak with the final copy), so every connection sending one cost its limit in memory, which
/// the allocator then kept (the soak's bad-input burst: +20 MiB of RSS after two such 413s).
/// The body is read and discarded instead, up to twice the limit (within the read deadline),
/// so that the client, still sending, reads the 413 rather than a reset; then the connection
/// is closed.
async fn refuse_declared_oversize(limit: usize, req: Request, next: Next) -> Response {
    let declared = req.headers().get(header::CONTENT_LENGTH).and_then(|v| v.to_str().ok()).and_then(|v| v.trim().parse::<u64>().ok());
    let Some(declared) = declared.filter(|&n| n > limit as u64) else {
        return next.run(req).await;
    };
    metrics::counter!("vloc_http_oversize_refused_total").increment(1);
    let mut body = req.into_body();
    let mut drained = 0usize;
    while drained <= 2 * limit {
        match std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await {
            Some(Ok(f)) => drained += f.data_ref().map_or(0, |d| d.len()),
            _ => break,
        }
    }
    let mut resp = ApiError::PayloadTooLarge(format!("request body over the limit: {declared} bytes declared, at most {limit} accepted")).into_response();
    resp.headers_mut().insert(header::CONNECTION, header::HeaderValue::from_static("close"));
    resp
}

/// A request body that fails once its deadline passes (and says so in `expired`).
struct Deadline {
    inner: Body,
    sleep: Pin<Box<tokio::time::Sleep>>,
    expired: Arc<AtomicBool>,
}

impl HttpBody for Deadline {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<http_body::Frame<Bytes>, axum::Error>>> {
        if let Poll::Ready(r) = Pin::new(&mut self.inner).poll_frame(cx) {
            return Poll::Ready(r);
        }
        if self.sleep.as_mut().poll(cx).is_ready() {
            self.expired.store(true, Ordering::Relaxed);
            return Poll::Ready(Some(Err(axum::Error::new("request body not received within the read timeout"))));
        }
        Poll::Pending
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// A body dribbled slower than the read timeout (counted from when the head arrived) answers
/// 408 whatever the handler made of the failed read, and the connection is closed (the rest of
/// the body is still on it): the slot is freed for other clients.
async fn read_deadline(timeout: Duration, req: Request, next: Next) -> Response {
    let (parts, body) = req.into_parts();
    if body.is_end_stream() {
        return next.run(Request::from_parts(parts, body)).await;
    }
    let expired = Arc::new(AtomicBool::new(false));
    let body = Body::new(Deadline { inner: body, sleep: Box::pin(tokio::time::sleep(timeout)), expired: expired.clone() });
    let resp = next.run(Request::from_parts(parts, body)).await;
    if !expired.load(Ordering::Relaxed) {
        return resp;
    }
    metrics::counter!("vloc_http_body_timeouts_total").increment(1);
    let mut resp = ApiError::RequestTimeout(format!("the request body did not arrive within {} s", timeout.as_secs_f64())).into_response();
    resp.headers_mut().insert(header::CONNECTION, header::HeaderValue::from_static("close"));
    resp
}

fn content_type(headers: &HeaderMap) -> String {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|s| s.split(';').next().unwrap_or("").trim().to_ascii_lowercase())
        .unwrap_or_default()
}

fn bytes_rejection(e: axum::extract::rejection::BytesRejection) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::PayloadTooLarge(format!("request body over the limit: {}", e.body_text()))
    } else {
        ApiError::BadRequest(format!("cannot read the request body: {}", e.body_text()))
    }
}

/// An image body: `image/png` or `image/jpeg` bytes, or `multipart/form-data` with a field
/// `image` (other text fields are returned, e.g. `last_action_ok`).
async fn image_body(state: &Arc<AppState>, req: Request) -> Result<(Bytes, HashMap<String, String>), ApiError> {
    let ct = content_type(req.headers());
    match ct.as_str() {
        "image/png" | "image/jpeg" | "image/jpg" => {
            let b = Bytes::from_request(req, state).await.map_err(bytes_rejection)?;
            Ok((b, HashMap::new()))
        }
        "multipart/form-data" => {
            let mut mp = Multipart::from_request(req, state).await.map_err(|e| ApiError::BadRequest(e.body_text()))?;
            let mut image = None;
            let mut fields = HashMap::new();
            loop {
                let field = match mp.next_field().await {
                    Ok(Some(f)) => f,
                    Ok(None) => break,
                    Err(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => return Err(ApiError::PayloadTooLarge(e.body_text())),
                    Err(e) => return Err(ApiError::BadRequest(format!("malformed multipart body: {}", e.body_text()))),
                };
                let name = field.name().unwrap_or_default().to_string();
                let data = field.bytes().await.map_err(|e| {
                    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
                        ApiError::PayloadTooLarge(e.body_text())
                    } else {
                        ApiError::BadRequest(format!("malformed multipart field '{name}': {}", e.body_text()))
                    }
                })?;
                if name == "image" {
                    image = Some(data);
                } else {
                    fields.insert(name, String::from_utf8_lossy(&data).into_owned());
                }
            }
            let image = image.ok_or_else(|| ApiError::BadRequest("multipart body has no field 'image'".into()))?;
            Ok((image, fields))
        }
        "" => Err(ApiError::UnsupportedMedia("missing Content-Type: send image/png, image/jpeg or multipart/form-data".into())),
        other => Err(ApiError::UnsupportedMedia(format!("Content-Type '{other}': expected image/png, image/jpeg or multipart/form-data"))),
    }
}

/// A JSON body, with serde's message (line, column, field) in the 400.
async fn json_body<T: DeserializeOwned>(state: &Arc<AppState>, req: Request) -> Result<T, ApiError> {
    let ct = content_type(req.headers());
    if !ct.is_empty() && ct != "application/json" {
        return Err(ApiError::UnsupportedMedia(format!("Content-Type '{ct}': expected application/json")));
    }
    let b = Bytes::from_request(req, state).await.map_err(bytes_rejection)?;
    serde_json::from_slice(&b).map_err(|e| ApiError::BadRequest(format!("malformed JSON body: {e}")))
}

fn query<T: DeserializeOwned>(uri: &axum::http::Uri) -> Result<T, ApiError> {
    Query::<T>::try_from_uri(uri).map(|q| q.0).map_err(|e| ApiError::BadRequest(format!("bad query string: {}", e.body_text())))
}

#[utoipa::path(get, path = "/healthz", responses((status = 200, description = "The process is up")))]
pub(crate) async fn healthz() -> Json<serde_json::Value> {
    Json(serde_json::json!({ "status": "ok" }))
}

/// A map's readiness: not draining and its episode store answering; the JSON of `/readyz`.
async fn readiness(s: &Arc<AppState>) -> (bool, serde_json::Value) {
    let l = &s.localizer;
    let st = s.clone();
    let live = tokio::task::spawn_blocking(move || st.episodes.live()).await.map_err(|e| e.to_string()).and_then(|r| r.map_err(|e| e.to_string()));
    let draining = s.draining.load(Ordering::SeqCst);
    let ready = !draining && live.is_ok();
    (
        ready,
        serde_json::json!({
            "ready": ready,
            "draining": draining,
            "index": { "images": l.index.len(), "model": l.index.meta.model.name, "dim": l.index.dim() },
            "map": s.graph.as_ref().map(|g| serde_json::json!({ "states": g.state_count(), "edges": g.edge_count() })),
            "memory_bytes": s.memory_bytes(),
            "episodes_open": live.as_ref().ok(),
            "episodes": { "store": s.episodes.kind(), "live": live.as_ref().ok(), "error": live.as_ref().err() },
        }),
    )
}

#[utoipa::path(get, path = "/readyz", responses((status = 200, description = "Index (and map) loaded, episode store reachable"),
    (status = 503, description = "Shutting down (draining), or the episode store cannot be reached")))]
async fn readyz(State(s): St) -> (StatusCode, Json<serde_json::Value>) {
    let (ready, body) = readiness(&s).await;
    (if ready { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE }, Json(body))
}

type MapsState = State<Arc<super::maps::Maps>>;

/// Every map's readiness (and memory): 200 when all are ready.
async fn maps_readyz(State(m): MapsState) -> (StatusCode, Json<serde_json::Value>) {
    let mut all = true;
    let mut maps = Vec::new();
    for e in &m.entries {
        let (ready, mut body) = readiness(&e.state).await;
        all &= ready;
        body["name"] = e.name.clone().into();
        maps.push(body);
    }
    let status = if all { StatusCode::OK } else { StatusCode::SERVICE_UNAVAILABLE };
    let draining = m.entries.iter().any(|e| e.state.draining.load(Ordering::SeqCst));
    let default = m.default.map(|i| m.entries[i].name.clone());
    (status, Json(serde_json::json!({ "ready": all, "draining": draining, "default": default, "maps": maps })))
}

/// `GET /maps`: the maps this service holds.
async fn list_maps(State(m): MapsState) -> Json<serde_json::Value> {
    let maps: Vec<serde_json::Value> = m
        .entries
        .iter()
        .enumerate()
        .map(|(i, e)| {
            let s = &e.state;
            serde_json::json!({
                "name": e.name,
                "default": m.default == Some(i),
                "routes": format!("/maps/{}/", e.name),
                "index": { "images": s.localizer.index.len(), "model": s.localizer.index.meta.model.name },
                "map": s.graph.as_ref().map(|g| serde_json::json!({ "states": g.state_count(), "edges": g.edge_count() })),
                "memory_bytes": s.memory_bytes(),
            })
        })
        .collect();
    Json(serde_json::json!({ "maps": maps }))
}

async fn maps_metrics(State(m): MapsState) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], m.entries[0].state.metrics.render())
}

#[utoipa::path(get, path = "/metrics", responses((status = 200, description = "Prometheus text format")))]
async fn metrics_route(State(s): St) -> impl IntoResponse {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], s.metrics.render())
}

#[utoipa::path(get, path = "/openapi.json", responses((status = 200, description = "This document")))]
async fn openapi_json() -> Json<utoipa::openapi::OpenApi> {
    let mut doc = ApiDoc::openapi();
    doc.merge(viewer::ViewerDoc::openapi());
    Json(doc)
}

#[utoipa::path(post, path = "/localize", params(LocalizeParams),
    request_body(content = Vec<u8>, description = "image/png, image/jpeg, or multipart/form-data with field `image`", content_type = "image/jpeg"),
    responses((status = 200, body = LocalizeResponse), (status = 400, body = ErrorEnvelope), (status = 413, body = ErrorEnvelope),
              (status = 415, body = ErrorEnvelope), (status = 503, body = ErrorEnvelope)))]
async fn localize(State(s): St, req: Request) -> Result<Json<LocalizeResponse>, ApiError> {
    let params: LocalizeParams = query(req.uri())?;
    let (bytes, _) = image_body(&s, req).await?;
    let (_, resp) = service::localize_bytes(&s, bytes, &params).await?;
    Ok(Json(resp))
}

#[utoipa::path(post, path = "/plan", request_body = PlanRequest,
    responses((status = 200, body = PlanResponse), (status = 400, body = ErrorEnvelope), (status = 404, body = ErrorEnvelope),
              (status = 422, body = ErrorEnvelope)))]
async fn plan(State(s): St, req: Request) -> Result<Json<PlanResponse>, ApiError> {
    let body: PlanRequest = json_body(&s, req).await?;
    Ok(Json(service::plan(&s, &body).await?))
}

/// Query of `GET /database`.
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct DatabaseParams {
    /// First entry (default 0).
    pub offset: Option<usize>,
    /// Entries at most (default and maximum 100,000).
    pub limit: Option<usize>,
}

#[utoipa::path(get, path = "/database", params(DatabaseParams),
    responses((status = 200, body = viewer::DatabasePage), (status = 400, body = ErrorEnvelope)))]
async fn database(State(s): St, uri: axum::http::Uri) -> Result<Json<viewer::DatabasePage>, ApiError> {
    let p: DatabaseParams = query(&uri)?;
    let limit = p.limit.unwrap_or(100_000).min(100_000);
    Ok(Json(viewer::database_page(&s.localizer.index, p.offset.unwrap_or(0), limit)))
}

/// Query of `GET /database/{id}/image`.
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct DatabaseImageParams {
    /// The original file instead of a thumbnail (default false).
    pub full: Option<bool>,
}

#[utoipa::path(get, path = "/database/{id}/image", params(("id" = usize, Path, description = "the database image's row in the index (`matches[].id` of /localize)"), DatabaseImageParams),
    responses((status = 200, description = "A PNG thumbnail (at most 160 px a side), or the original file with full=true", content_type = "image/png"),
              (status = 400, body = ErrorEnvelope), (status = 404, body = ErrorEnvelope)))]
async fn database_image(State(s): St, Path(id): Path<String>, uri: axum::http::Uri) -> Result<Response, ApiError> {
    let p: DatabaseImageParams = query(&uri)?;
    let id: usize = id.parse().map_err(|_| ApiError::BadRequest(format!("database image id '{id}': expected a non-negative integer")))?;
    let st = s.clone();
    let (bytes, ct) = tokio::task::spawn_blocking(move || match p.full {
        Some(true) => viewer::database_file(&st.localizer.index, id),
        _ => viewer::database_thumbnail(&st.localizer.index, id, viewer::THUMB_MAX_SIDE).map(|b| (b, "image/png")),
    })
    .await
    .map_err(|e| ApiError::Internal(format!("worker task failed: {e}")))??;
    Ok(([(header::CONTENT_TYPE, ct), (header::CACHE_CONTROL, "max-age=3600")], bytes).into_response())
}

#[utoipa::path(post, path = "/episodes", request_body = CreateEpisode,
    responses((status = 201, body = EpisodeCreated), (status = 400, body = ErrorEnvelope), (status = 422, body = ErrorEnvelope),
              (status = 429, body = ErrorEnvelope)))]
async fn create_episode(State(s): St, req: Request) -> Result<(StatusCode, Json<EpisodeCreated>), ApiError> {
    let body: CreateEpisode = json_body(&s, req).await?;
    Ok((StatusCode::CREATED, Json(episodes::create(&s, body).await?)))
}

#[utoipa::path(post, path = "/episodes/{id}/step", params(("id" = String, Path), StepParams),
    request_body(content = Vec<u8>, description = "the current observation: image/png, image/jpeg, or multipart/form-data with `image` (and optionally `last_action_ok`)", content_type = "image/jpeg"),
    responses((status = 200, body = StepOut), (status = 404, body = ErrorEnvelope), (status = 409, body = ErrorEnvelope), (status = 415, body = ErrorEnvelope)))]
async fn step_episode(State(s): St, Path(id): Path<String>, req: Request) -> Result<Response, ApiError> {
    let params: StepParams = query(req.uri())?;
    let (bytes, fields) = image_body(&s, req).await?;
    let ok = match (params.last_action_ok, fields.get("last_action_ok")) {
        (Some(v), _) => v,
        (None, Some(f)) => f
            .trim()
            .parse::<bool>()
            .map_err(|_| ApiError::BadRequest(format!("last_action_ok = '{f}': expected true or false")))?,
        (None, None) => true,
    };
    let (out, t) = episodes::step(&s, &id, bytes, ok, params.seq).await?;
    // The store's share of the step, in the standard Server-Timing header (what `vloc bench
    // episodes` reads).
    let timing = format!("store-load;dur={:.3}, store-save;dur={:.3}", t.load_ms, t.save_ms);
    Ok(([(header::HeaderName::from_static("server-timing"), timing)], Json(out)).into_response())
}

#[utoipa::path(get, path = "/episodes/{id}", params(("id" = String, Path)),
    responses((status = 200, body = EpisodeInfo), (status = 404, body = ErrorEnvelope)))]
async fn get_episode(State(s): St, Path(id): Path<String>) -> Result<Json<EpisodeInfo>, ApiError> {
    Ok(Json(episodes::info(&s, &id).await?))
}

#[utoipa::path(delete, path = "/episodes/{id}", params(("id" = String, Path)),
    responses((status = 204), (status = 404, body = ErrorEnvelope)))]
async fn delete_episode(State(s): St, Path(id): Path<String>) -> Result<StatusCode, ApiError> {
    episodes::remove(&s, &id).await?;
    Ok(StatusCode::NO_CONTENT)
}
