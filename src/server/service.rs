//! The operations behind the routes: decode -> embed (batched) -> search -> estimate -> snap,
//! place resolution and planning. Handlers call these and nothing else.

use super::{ApiError, AppState};
use crate::geometry::Pose;
use crate::localize::{Estimator, PoseEstimate};
use crate::map::{NavGraph, StateId};
use crate::plan::PlanReport;
use base64::Engine;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Instant;
use utoipa::ToSchema;

/// Query parameters of `/localize`.
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
#[serde(deny_unknown_fields)]
pub struct LocalizeParams {
    /// Matches retrieved (default: the server's `--k`).
    pub k: Option<usize>,
    /// `top1`, `consensus` or `refine` (default: the server's `--estimator`).
    pub estimator: Option<String>,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MatchOut {
    /// The database image's row in the index (`GET /database/{id}/image`).
    pub id: usize,
    pub image: String,
    pub similarity: f32,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw_deg: f64,
}

/// Per-stage timings of one localization, in milliseconds.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Timing {
    pub decode: f64,
    /// Waiting for the extraction worker.
    pub queue: f64,
    /// The forward pass of the batch this image was in.
    pub forward: f64,
    pub batch_size: usize,
    pub search: f64,
    pub total: f64,
}

/// The `POST /localize` response: the `vloc localize --json` object plus `state` and timings.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct LocalizeResponse {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw_deg: f64,
    /// Confidence in [0, 1].
    pub score: f64,
    pub estimator: String,
    /// The graph state the estimate snaps to (absent without a map).
    pub state: Option<StateId>,
    pub matches: Vec<MatchOut>,
    pub timing_ms: Timing,
}

impl LocalizeResponse {
    fn new(e: &PoseEstimate, state: Option<StateId>, timing_ms: Timing) -> Self {
        Self {
            x: e.pose.x,
            y: e.pose.y,
            z: e.pose.z,
            yaw_deg: e.pose.yaw_deg(),
            score: e.score,
            estimator: e.estimator.as_str().into(),
            state,
            matches: e
                .matches
                .iter()
                .map(|m| MatchOut {
                    id: m.id,
                    image: m.image.clone(),
                    similarity: m.similarity,
                    x: m.pose.x,
                    y: m.pose.y,
                    z: m.pose.z,
                    yaw_deg: m.pose.yaw_deg(),
                })
                .collect(),
            timing_ms,
        }
    }
}

fn parse_params(state: &AppState, p: &LocalizeParams) -> Result<(usize, Estimator), ApiError> {
    let k = p.k.unwrap_or(state.localizer.k);
    if k == 0 || k > 1000 {
        return Err(ApiError::BadRequest(format!("k = {k}: expected 1..=1000")));
    }
    let est = match &p.estimator {
        None => state.localizer.estimator,
        Some(s) => s.parse::<Estimator>().map_err(ApiError::BadRequest)?,
    };
    Ok((k, est))
}

async fn blocking<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> Result<T, ApiError> {
    tokio::task::spawn_blocking(f).await.map_err(|e| ApiError::Internal(format!("worker task failed: {e}")))
}

/// Images up to this many pixels are decoded inline (512 x 512: a few ms at most).
pub const INLINE_DECODE_MAX_PIXELS: u64 = 512 * 512;
/// Databases up to this many descriptor floats (16 MB: e.g. 3,276 x 1280) are searched on the
/// request's own task (see `localize_bytes`).
pub const INLINE_SEARCH_MAX_FLOATS: usize = 4 << 20;

/// Decode, embed (through the batcher), search, estimate, snap.
pub async fn localize_bytes(state: &Arc<AppState>, bytes: axum::body::Bytes, params: &LocalizeParams) -> Result<(PoseEstimate, LocalizeResponse), ApiError> {
    let t0 = Instant::now();
    let (k, estimator) = parse_params(state, params)?;
    let max_pixels = state.cfg.max_pixels;
    // A small image (the 224x224 JPEG of a game frame: ~0.4 ms) is decoded on the async worker:
    // the round trip through the blocking pool costs two thread wake-ups, which on loaded cores
    // cost more than the decode. Larger ones (up to `max_pixels`) go to the blocking pool.
    // The header is read once here: it refuses bad input (wrong format, over the pixel limit)
    // before anything is decoded, and its size picks the thread.
    // (The header's decoder is not Send: it must be gone before the await.)
    let inline = match crate::util::read_image_header(&bytes, max_pixels)? {
        h if h.pixels() <= INLINE_DECODE_MAX_PIXELS => Some(h.decode()?),
        _ => None,
    };
    let image = match inline {
        Some(image) => image,
        None => blocking(move || crate::util::decode_image(&bytes, max_pixels)).await??,
    };
    let decode = t0.elapsed().as_secs_f64() * 1e3;
    // The refine estimator aligns the image itself: keep a copy (224x224 RGB: 150 KB).
    let query = (estimator == Estimator::Refine).then(|| image.clone());
    let emb = state.batcher.embed(image).await?;
    let t_search = Instant::now();
    let st = state.clone();
    let finish = move || -> Result<_, ApiError> {
        let l = &st.localizer;
        let matches = l.matches(&emb.descriptor, k, l.mode)?;
        let estimate = l.estimate_matches(query.as_ref(), matches, estimator)?;
        let snapped = match &st.graph {
            Some(g) => Some(g.snap(&estimate.pose)?),
            None => None,
        };
        Ok((estimate, snapped))
    };
    // As with decoding: a search over a small database (an exact scan of a few MB, ~0.3 ms) is
    // cheaper than the blocking pool's two thread wake-ups, which were a quarter of the
    // server's own time per request once the forward pass took 10 ms. Large databases and
    // the refine estimator (hundreds of ms) go to the blocking pool.
    let small = state.localizer.index.len() * state.localizer.index.dim() <= INLINE_SEARCH_MAX_FLOATS;
    let (estimate, snapped) = if small && estimator != Estimator::Refine { finish()? } else { blocking(finish).await?? };
    let search = t_search.elapsed().as_secs_f64() * 1e3;
    let total = t0.elapsed().as_secs_f64() * 1e3;
    for (stage, ms) in [("decode", decode), ("queue", emb.queue_ms), ("forward", emb.forward_ms), ("search", search), ("total", total)] {
        metrics::histogram!("vloc_localize_stage_seconds", "stage" => stage).record(ms / 1e3);
    }
    let timing = Timing { decode, queue: emb.queue_ms, forward: emb.forward_ms, batch_size: emb.batch_size, search, total };
    let resp = LocalizeResponse::new(&estimate, snapped, timing);
    Ok((estimate, resp))
}

/// A pose in a request (degrees at the edge).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PoseIn {
    pub x: f64,
    pub y: f64,
    #[serde(default)]
    pub z: f64,
    pub yaw_deg: f64,
}

/// A place: exactly one of a pose, a graph state id, or an image (base64 PNG/JPEG).
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Place {
    pub pose: Option<PoseIn>,
    pub state: Option<StateId>,
    pub image: Option<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Start,
    Goal,
}

impl Role {
    fn as_str(self) -> &'static str {
        match self {
            Role::Start => "start",
            Role::Goal => "goal",
        }
    }
}

pub fn graph(state: &AppState) -> Result<&Arc<NavGraph>, ApiError> {
    state
        .graph
        .as_ref()
        .ok_or_else(|| ApiError::Unavailable("no map is loaded: start the server with --map static-maps/NAME/map.yaml".into()))
}

/// Decode a base64 image field (a `data:image/...;base64,` prefix is accepted).
pub fn decode_base64_image(field: &str, s: &str) -> Result<axum::body::Bytes, ApiError> {
    let payload = match s.find(";base64,") {
        Some(i) if s.starts_with("data:") => &s[i + 8..],
        _ => s,
    };
    base64::engine::general_purpose::STANDARD
        .decode(payload.trim())
        .map(axum::body::Bytes::from)
        .map_err(|e| ApiError::BadRequest(format!("{field}: not valid base64: {e}")))
}

/// Resolve a place to a graph state. A pose goal must be a free state (typed 422 otherwise); a
/// pose start in an occupied cell is snapped (an estimate can graze a wall); image places are
/// localized and snapped.
pub async fn resolve_place(state: &Arc<AppState>, place: &Place, role: Role) -> Result<(StateId, Option<LocalizeResponse>), ApiError> {
    let g = graph(state)?.clone();
    let what = role.as_str();
    let given = [place.pose.is_some(), place.state.is_some(), place.image.is_some()].iter().filter(|b| **b).count();
    if given != 1 {
        return Err(ApiError::BadRequest(format!("{what}: give exactly one of \"pose\", \"state\" or \"image\" (got {given})")));
    }
    if let Some(id) = place.state {
        if (id as usize) >= g.state_count() {
            return Err(ApiError::NotFound(format!("{what}: state {id} does not exist (the graph has {} states)", g.state_count())));
        }
        return Ok((id, None));
    }
    if let Some(p) = place.pose {
        if ![p.x, p.y, p.z, p.yaw_deg].iter().all(|v| v.is_finite()) {
            return Err(ApiError::BadRequest(format!("{what}: pose components must be finite numbers")));
        }
        let pose = Pose::from_degrees(p.x, p.y, p.z, p.yaw_deg);
        let s = match role {
            Role::Start => crate::plan::start_state(&g, &pose)?,
            Role::Goal => g.state_at(&pose, what)?,
        };
        return Ok((s, None));
    }
    let bytes = decode_base64_image(&format!("{what}.image"), place.image.as_deref().unwrap_or_default())?;
    let (_, resp) = localize_bytes(state, bytes, &LocalizeParams::default()).await?;
    let s = resp.state.ok_or_else(|| ApiError::Internal("localized without a graph".into()))?;
    Ok((s, Some(resp)))
}

#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanRequest {
    pub from: Place,
    pub to: Place,
}

/// Timings of one `/plan`, in milliseconds.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PlanTiming {
    /// Resolving both places (localizing image places).
    pub resolve: f64,
    /// The planner itself (Dijkstra, on the planning thread).
    pub plan: f64,
    pub total: f64,
}

/// The `POST /plan` response: the `vloc plan --json` object plus timings.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct PlanResponse {
    #[serde(flatten)]
    pub report: PlanReport,
    pub timing_ms: PlanTiming,
}

/// `POST /plan`.
pub async fn plan(state: &Arc<AppState>, req: &PlanRequest) -> Result<PlanResponse, ApiError> {
    let t0 = Instant::now();
    let (from, _) = resolve_place(state, &req.from, Role::Start).await?;
    let (to, _) = resolve_place(state, &req.to, Role::Goal).await?;
    let resolve = t0.elapsed().as_secs_f64() * 1e3;
    let planner = state.planner.clone().ok_or_else(|| ApiError::Unavailable("no map is loaded: start the server with --map static-maps/NAME/map.yaml".into()))?;
    let (report, plan) = blocking(move || -> Result<(PlanReport, f64), ApiError> {
        let t = Instant::now();
        let (p, route) = planner.plan(from, to)?;
        let ms = t.elapsed().as_secs_f64() * 1e3;
        metrics::counter!("vloc_plan_total", "route" => match route {
            crate::plan::PlanRoute::Tree => "tree",
            crate::plan::PlanRoute::Search => "search",
        })
        .increment(1);
        Ok((PlanReport::new(planner.graph(), &p), ms))
    })
    .await??;
    Ok(PlanResponse { report, timing_ms: PlanTiming { resolve, plan, total: t0.elapsed().as_secs_f64() * 1e3 } })
}
