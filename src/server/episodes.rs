//! Navigation episodes on the server: the LB re-planning policy driven step by step by a
//! client that owns the environment (e.g. IG-Net's evaluation code driving a game).

use super::service::{self, Place, Role};
use super::{ApiError, AppState};
use crate::agents::{Agent, LbAgent, LbConfig, Percept, PoseSource};
use crate::geometry::Pose;
use crate::map::StateId;
use crate::plan::ReplanConfig;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use utoipa::ToSchema;

/// The agent's localizer on the server: the shared batcher and index, with the episode's
/// estimator (by default `top1` for the printed LB and the server's own for ours).
pub struct ServerPoseSource {
    state: Arc<AppState>,
    estimator: crate::localize::Estimator,
}

impl ServerPoseSource {
    fn estimate(&self, image: &image::RgbImage) -> anyhow::Result<crate::localize::PoseEstimate> {
        let emb = self.state.batcher.embed_blocking(image.clone())?;
        let l = &self.state.localizer;
        let matches = l.matches(&emb.descriptor, l.k, l.mode)?;
        Ok(l.estimate_matches(Some(image), matches, self.estimator)?)
    }
}

impl PoseSource for ServerPoseSource {
    fn localize(&self, image: &image::RgbImage) -> anyhow::Result<Pose> {
        Ok(self.estimate(image)?.pose)
    }
    fn hypotheses(&self, image: &image::RgbImage) -> anyhow::Result<Vec<crate::agents::Hypothesis>> {
        Ok(crate::agents::hypotheses_of(&self.estimate(image)?))
    }
    fn view_similarity(&self, a: &image::RgbImage, b: &image::RgbImage) -> anyhow::Result<Option<f64>> {
        let da = self.state.batcher.embed_blocking(a.clone())?;
        let db = self.state.batcher.embed_blocking(b.clone())?;
        Ok(Some(crate::agents::cosine(&da.descriptor, &db.descriptor)))
    }
}

#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CreateEpisode {
    pub goal: Place,
    /// Re-plan every N steps (Rosano et al.: 5).
    #[serde(default = "default_replan_every")]
    pub replan_every: usize,
    /// Which LB: `markov` (default: our LB, a belief over the graph states moved by the
    /// actions and weighed by the localizations, with learned blocked edges and escapes) or
    /// `nearest` (the nearest neighbour's pose alone: Rosano et al.'s LB as printed).
    #[serde(default)]
    pub belief: Option<String>,
    /// The localization estimator of the agent's re-plans and goal image: `top1`, `consensus`
    /// or `refine` (needs a database with depth). Default: `top1` for `nearest` (as printed),
    /// the server's estimator for `markov`.
    #[serde(default)]
    pub estimator: Option<String>,
}

fn default_replan_every() -> usize {
    5
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct EpisodeCreated {
    pub id: String,
    pub goal_state: StateId,
}

#[derive(Debug, Clone, Copy, Serialize, ToSchema)]
pub struct EstimateOut {
    pub x: f64,
    pub y: f64,
    pub yaw_deg: f64,
    pub state: StateId,
}

/// One step's answer (also one row of the episode's history).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StepOut {
    pub step: usize,
    pub action: String,
    pub replanned: bool,
    /// `initial`, `periodic`, `invalid` or `loop` when `replanned`.
    pub reason: Option<String>,
    /// The localization of this step's re-plan.
    pub estimate: Option<EstimateOut>,
    pub remaining_actions: usize,
    /// The agent believes it stands at the goal.
    pub arrived: bool,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct EpisodeInfo {
    pub id: String,
    pub goal_state: StateId,
    pub replan_every: usize,
    pub steps: usize,
    pub arrived: bool,
    pub history: Vec<StepOut>,
}

struct Episode {
    agent: LbAgent<ServerPoseSource>,
    goal_state: StateId,
    replan_every: usize,
    history: Vec<StepOut>,
    last_used: Instant,
}

/// Open episodes with a count cap and idle expiry.
pub struct EpisodeStore {
    max: usize,
    idle: Duration,
    next: AtomicU64,
    salt: u64,
    map: Mutex<HashMap<String, Arc<Mutex<Episode>>>>,
}

impl EpisodeStore {
    pub fn new(max: usize, idle: Duration) -> Self {
        let salt = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
        Self { max, idle, next: AtomicU64::new(1), salt, map: Mutex::new(HashMap::new()) }
    }

    pub fn len(&self) -> usize {
        self.map.lock().expect("episode map").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Drop episodes idle longer than the limit; returns how many.
    pub fn sweep(&self) -> usize {
        let mut m = self.map.lock().expect("episode map");
        let before = m.len();
        let idle = self.idle;
        m.retain(|_, e| e.lock().map(|e| e.last_used.elapsed() < idle).unwrap_or(false));
        let n = before - m.len();
        metrics::gauge!("vloc_episodes_open").set(m.len() as f64);
        n
    }

    fn get(&self, id: &str) -> Result<Arc<Mutex<Episode>>, ApiError> {
        self.sweep();
        self.map.lock().expect("episode map").get(id).cloned().ok_or_else(|| ApiError::NotFound(format!("no episode '{id}' (finished, deleted or expired)")))
    }

    fn insert(&self, ep: Episode) -> Result<String, ApiError> {
        self.sweep();
        let mut m = self.map.lock().expect("episode map");
        if m.len() >= self.max {
            return Err(ApiError::TooManyRequests(format!("{} episodes are open (the maximum): delete one or wait for idle ones to expire", self.max)));
        }
        let n = self.next.fetch_add(1, Ordering::Relaxed);
        let id = format!("ep-{n}-{:08x}", (self.salt ^ n.wrapping_mul(0x9E37_79B9_7F4A_7C15)) as u32);
        m.insert(id.clone(), Arc::new(Mutex::new(ep)));
        metrics::gauge!("vloc_episodes_open").set(m.len() as f64);
        Ok(id)
    }

    pub fn remove(&self, id: &str) -> Result<(), ApiError> {
        let mut m = self.map.lock().expect("episode map");
        let r = m.remove(id).map(|_| ()).ok_or_else(|| ApiError::NotFound(format!("no episode '{id}'")));
        metrics::gauge!("vloc_episodes_open").set(m.len() as f64);
        r
    }
}

/// Expire idle episodes in the background every few seconds.
pub fn spawn_sweeper(state: Arc<AppState>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            state.episodes.sweep();
        }
    })
}

/// `POST /episodes`.
pub async fn create(state: &Arc<AppState>, req: CreateEpisode) -> Result<EpisodeCreated, ApiError> {
    if req.replan_every == 0 || req.replan_every > 10_000 {
        return Err(ApiError::BadRequest(format!("replan_every = {}: expected 1..=10000", req.replan_every)));
    }
    let graph = service::graph(state)?.clone();
    let (goal_state, _) = service::resolve_place(state, &req.goal, Role::Goal).await?;
    use crate::localize::Estimator;
    let own = state.localizer.estimator;
    let (base, default_estimator) = match req.belief.as_deref() {
        None | Some("markov") => (LbConfig::markov(), own),
        Some("nearest") => (LbConfig::printed(), Estimator::Top1),
        Some(other) => return Err(ApiError::BadRequest(format!("belief = {other:?}: expected \"markov\" or \"nearest\""))),
    };
    let estimator = match req.estimator.as_deref() {
        None => default_estimator,
        Some(e) => e.parse::<Estimator>().map_err(|_| ApiError::BadRequest(format!("estimator = {e:?}: expected \"top1\", \"consensus\" or \"refine\"")))?,
    };
    if estimator == Estimator::Refine && state.localizer.refiner.is_none() {
        return Err(ApiError::BadRequest("estimator = \"refine\": this server's database has no depth (start it with a database that has a depth column)".into()));
    }
    let cfg = LbConfig { replan: ReplanConfig { every: req.replan_every, ..ReplanConfig::default() }, ..base };
    let mut agent = LbAgent::new(graph, ServerPoseSource { state: state.clone(), estimator }, cfg);
    agent.reset_to_state(goal_state);
    let id = state.episodes.insert(Episode { agent, goal_state, replan_every: req.replan_every, history: Vec::new(), last_used: Instant::now() })?;
    Ok(EpisodeCreated { id, goal_state })
}

/// `POST /episodes/{id}/step`: one observation in, one action out.
pub async fn step(state: &Arc<AppState>, id: &str, image: axum::body::Bytes, last_action_ok: bool) -> Result<StepOut, ApiError> {
    let ep = state.episodes.get(id)?;
    let max_pixels = state.cfg.max_pixels;
    let image = tokio::task::spawn_blocking(move || crate::util::decode_image(&image, max_pixels))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))??;
    // The agent localizes synchronously through the batcher: run it on the blocking pool.
    tokio::task::spawn_blocking(move || -> Result<StepOut, ApiError> {
        let mut ep = ep.lock().map_err(|_| ApiError::Internal("episode state poisoned by an earlier failure".into()))?;
        ep.last_used = Instant::now();
        let before = ep.agent.replan_log().len();
        let action = ep
            .agent
            .act(&Percept { image: &image, moved: last_action_ok })
            .map_err(|e| match e.downcast::<crate::server::batcher::BatchError>() {
                Ok(b) => ApiError::from(b),
                Err(e) => ApiError::Internal(format!("{e:#}")),
            })?;
        let log = ep.agent.replan_log();
        let replan = (log.len() > before).then(|| log[log.len() - 1]);
        let out = StepOut {
            step: ep.history.len(),
            action: action.as_str().into(),
            replanned: replan.is_some(),
            reason: replan.map(|r| r.reason.as_str().to_string()),
            estimate: replan.map(|r| EstimateOut { x: r.estimate.x, y: r.estimate.y, yaw_deg: r.estimate.yaw_deg(), state: r.state }),
            remaining_actions: ep.agent.remaining_actions(),
            arrived: ep.agent.declares_arrival(),
        };
        ep.history.push(out.clone());
        Ok(out)
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))?
}

/// `GET /episodes/{id}`.
pub fn info(state: &AppState, id: &str) -> Result<EpisodeInfo, ApiError> {
    let ep = state.episodes.get(id)?;
    let ep = ep.lock().map_err(|_| ApiError::Internal("episode state poisoned".into()))?;
    Ok(EpisodeInfo {
        id: id.to_string(),
        goal_state: ep.goal_state,
        replan_every: ep.replan_every,
        steps: ep.history.len(),
        arrived: ep.agent.declares_arrival(),
        history: ep.history.clone(),
    })
}

/// Only for documentation: `last_action_ok` as a query parameter of the step route.
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
pub struct StepParams {
    /// Whether the previous action moved the agent (false = blocked). Default true.
    pub last_action_ok: Option<bool>,
}

