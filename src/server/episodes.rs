//! Navigation episodes on the server: the LB re-planning policy driven step by step by a
//! client that owns the environment (e.g. IG-Net's evaluation code driving a game). Between
//! steps an episode lives in the server's [`EpisodeStore`](super::store::EpisodeStore): this
//! process's memory, or Redis shared by replicas (the agent's whole state as an
//! [`EpisodeRecord`]).

use super::service::{self, Place, Role};
use super::store::{StoreTime, Stepped};
use super::{ApiError, AppState};
use crate::agents::{Agent, LbAgent, LbConfig, LbState, Percept, PoseSource};
use crate::geometry::Pose;
use crate::map::StateId;
use crate::plan::ReplanConfig;
use serde::{Deserialize, Serialize};
use std::sync::Arc;
use std::time::Duration;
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

#[derive(Debug, Clone, Copy, Serialize, Deserialize, ToSchema)]
pub struct EstimateOut {
    pub x: f64,
    pub y: f64,
    pub yaw_deg: f64,
    pub state: StateId,
}

/// One step's answer (also one row of the episode's history).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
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

/// What an episode was created with: enough to build its agent's configuration again.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    pub goal_state: StateId,
    pub replan_every: usize,
    /// `markov` or `nearest`.
    pub belief: String,
    /// The agent's estimator (`top1`, `consensus`, `refine`).
    pub estimator: String,
}

impl EpisodeSpec {
    /// The agent's configuration and localization estimator.
    fn agent_config(&self) -> Result<(LbConfig, crate::localize::Estimator), ApiError> {
        let base = match self.belief.as_str() {
            "markov" => LbConfig::markov(),
            "nearest" => LbConfig::printed(),
            other => return Err(ApiError::BadRequest(format!("belief = {other:?}: expected \"markov\" or \"nearest\""))),
        };
        let estimator = self
            .estimator
            .parse::<crate::localize::Estimator>()
            .map_err(|_| ApiError::BadRequest(format!("estimator = {:?}: expected \"top1\", \"consensus\" or \"refine\"", self.estimator)))?;
        Ok((LbConfig { replan: ReplanConfig { every: self.replan_every, ..ReplanConfig::default() }, ..base }, estimator))
    }
}

/// An episode's whole state as a shared store keeps it between steps (JSON).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// 2: this layout (1 had the same fields, but its store counted versions up where 2 writes a
    /// random token). A replica of another layout refuses the record instead of misreading it.
    pub format: u32,
    pub spec: EpisodeSpec,
    pub agent: LbState,
    pub history: Vec<StepOut>,
}

const RECORD_FORMAT: u32 = 2;

/// An open episode: the live agent, its creation parameters and its history.
pub struct Episode {
    agent: LbAgent<ServerPoseSource>,
    pub spec: EpisodeSpec,
    pub history: Vec<StepOut>,
}

impl Episode {
    pub fn record(&self) -> EpisodeRecord {
        EpisodeRecord { format: RECORD_FORMAT, spec: self.spec.clone(), agent: self.agent.state(), history: self.history.clone() }
    }

    /// The episode a record was taken from, on this server's graph and localizer.
    pub fn from_record(state: &Arc<AppState>, rec: EpisodeRecord) -> Result<Self, ApiError> {
        if rec.format != RECORD_FORMAT {
            return Err(ApiError::Internal(format!("a stored episode has format {} (this server reads {RECORD_FORMAT}): replicas of different versions share the store", rec.format)));
        }
        let graph = service::graph(state)?.clone();
        let (cfg, estimator) = rec.spec.agent_config()?;
        let agent = LbAgent::restore(graph, ServerPoseSource { state: state.clone(), estimator }, cfg, rec.agent)
            .map_err(|e| ApiError::Internal(format!("a stored episode does not fit this server's map: {e:#}")))?;
        Ok(Episode { agent, spec: rec.spec, history: rec.history })
    }
}

/// Expire idle episodes in the background every few seconds.
pub fn spawn_sweeper(state: Arc<AppState>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tick.tick().await;
            let st = state.clone();
            if let Ok(Err(e)) = tokio::task::spawn_blocking(move || st.episodes.sweep()).await {
                tracing::warn!("expiring idle episodes: {e}");
            }
        }
    })
}

/// `POST /episodes`.
pub async fn create(state: &Arc<AppState>, req: CreateEpisode) -> Result<EpisodeCreated, ApiError> {
    if req.replan_every == 0 || req.replan_every > 10_000 {
        return Err(ApiError::BadRequest(format!("replan_every = {}: expected 1..=10000", req.replan_every)));
    }
    let graph = service::graph(state)?.clone();
    use crate::localize::Estimator;
    let own = state.localizer.estimator;
    let (belief, default_estimator) = match req.belief.as_deref() {
        None | Some("markov") => ("markov", own),
        Some("nearest") => ("nearest", Estimator::Top1),
        Some(other) => return Err(ApiError::BadRequest(format!("belief = {other:?}: expected \"markov\" or \"nearest\""))),
    };
    let estimator = match req.estimator.as_deref() {
        None => default_estimator,
        Some(e) => e.parse::<Estimator>().map_err(|_| ApiError::BadRequest(format!("estimator = {e:?}: expected \"top1\", \"consensus\" or \"refine\"")))?,
    };
    if estimator == Estimator::Refine && state.localizer.refiner.is_none() {
        return Err(ApiError::BadRequest("estimator = \"refine\": this server's database has no depth (start it with a database that has a depth column)".into()));
    }
    let (goal_state, _) = service::resolve_place(state, &req.goal, Role::Goal).await?;
    let spec = EpisodeSpec { goal_state, replan_every: req.replan_every, belief: belief.into(), estimator: estimator.as_str().into() };
    let (cfg, _) = spec.agent_config()?;
    let mut agent = LbAgent::new(graph, ServerPoseSource { state: state.clone(), estimator }, cfg);
    agent.reset_to_state(goal_state);
    let ep = Episode { agent, spec, history: Vec::new() };
    let st = state.clone();
    let id = tokio::task::spawn_blocking(move || st.episodes.insert(ep)).await.map_err(|e| ApiError::Internal(e.to_string()))??;
    Ok(EpisodeCreated { id, goal_state })
}

/// `POST /episodes/{id}/step`: one observation in, one action out. With `seq` (the step's
/// number, 0 for the first) a step already taken is answered from the history instead of
/// taken again, so a client or balancer may retry a step whose answer it did not get.
pub async fn step(state: &Arc<AppState>, id: &str, image: axum::body::Bytes, last_action_ok: bool, seq: Option<usize>) -> Result<(StepOut, StoreTime), ApiError> {
    let max_pixels = state.cfg.max_pixels;
    let image = tokio::task::spawn_blocking(move || crate::util::decode_image(&image, max_pixels))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))??;
    // The agent localizes synchronously through the batcher (and a shared store is a blocking
    // client): run it on the blocking pool.
    let (st, id) = (state.clone(), id.to_string());
    tokio::task::spawn_blocking(move || -> Result<(StepOut, StoreTime), ApiError> {
        let rebuild = |rec: EpisodeRecord| Episode::from_record(&st, rec);
        st.episodes.update(&id, &rebuild, &mut |ep: &mut Episode| {
            if let Some(seq) = seq {
                if let Some(done) = ep.history.get(seq) {
                    metrics::counter!("vloc_episode_steps_replayed_total").increment(1);
                    return Ok(Stepped::Replayed(done.clone()));
                }
                if seq > ep.history.len() {
                    return Err(ApiError::Conflict(format!("seq = {seq}: episode '{id}' has taken {} steps, so the next is seq = {}", ep.history.len(), ep.history.len())));
                }
            }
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
            Ok(Stepped::Advanced(out))
        })
    })
    .await
    .map_err(|e| ApiError::Internal(e.to_string()))?
}

/// `GET /episodes/{id}`.
pub async fn info(state: &Arc<AppState>, id: &str) -> Result<EpisodeInfo, ApiError> {
    let (st, key) = (state.clone(), id.to_string());
    let (spec, history) = tokio::task::spawn_blocking(move || st.episodes.read(&key)).await.map_err(|e| ApiError::Internal(e.to_string()))??;
    Ok(EpisodeInfo {
        id: id.to_string(),
        goal_state: spec.goal_state,
        replan_every: spec.replan_every,
        steps: history.len(),
        // What the agent said at its last step (a new episode has not arrived).
        arrived: history.last().is_some_and(|s| s.arrived),
        history,
    })
}

/// `DELETE /episodes/{id}`.
pub async fn remove(state: &Arc<AppState>, id: &str) -> Result<(), ApiError> {
    let (st, key) = (state.clone(), id.to_string());
    tokio::task::spawn_blocking(move || st.episodes.remove(&key)).await.map_err(|e| ApiError::Internal(e.to_string()))??;
    Ok(())
}

/// Only for documentation: `last_action_ok` as a query parameter of the step route.
#[derive(Debug, Clone, Default, Deserialize, utoipa::IntoParams)]
pub struct StepParams {
    /// Whether the previous action moved the agent (false = blocked). Default true.
    pub last_action_ok: Option<bool>,
    /// The step's number (0 = the first): a step already taken is answered from the history,
    /// not taken again, so a retried request is safe; a number ahead of the episode is 409.
    pub seq: Option<usize>,
}

