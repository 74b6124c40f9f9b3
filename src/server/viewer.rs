//! The map viewer: a browser page embedded in the binary (plain HTML/CSS/JS, no build step, no
//! network at run time) and the read-only data it draws: the static map as a PNG with its
//! metric frame, the graph's states, thumbnails of the database images, and the files of an
//! evaluation report (`vloc eval nav --out DIR`).
//!
//! `vloc serve` mounts this router beside the API (the page then localizes, plans and opens live
//! episodes); `vloc report serve DIR` mounts it alone, with only a report and a map.

use super::ApiError;
use crate::map::{MapError, MapGraphOptions, NavGraph, StaticMap};
use axum::extract::{Path as UrlPath, State};
use axum::http::header;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use utoipa::ToSchema;

/// The page and its two assets, compiled in.
pub const INDEX_HTML: &str = include_str!("viewer/index.html");
pub const APP_JS: &str = include_str!("viewer/app.js");
pub const STYLE_CSS: &str = include_str!("viewer/style.css");

/// The files of a report directory the viewer may read (nothing else is served from it).
pub const REPORT_FILES: [&str; 5] = ["trajectories.jsonl", "episodes.jsonl", "episodes.json", "summary.json", "results.md"];

/// Longest side of a database thumbnail, in pixels.
pub const THUMB_MAX_SIDE: u32 = 160;

#[derive(Debug, thiserror::Error)]
pub enum ViewerError {
    #[error("no map is loaded: start the server with --map static-maps/NAME/map.yaml")]
    NoMap,
    #[error("no report directory is served: start with `vloc report serve DIR` or `vloc serve --report DIR`")]
    NoReport,
    #[error("'{name}' is not a report file: expected one of {}", REPORT_FILES.join(", "))]
    NotAReportFile { name: String },
    #[error("the report has no {name} ({path})")]
    MissingReportFile { name: String, path: String },
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    #[error("database image {id} does not exist (the index has {count} images)")]
    UnknownPlace { id: usize, count: usize },
    #[error("the index records no database directory: its images cannot be shown")]
    NoDatabase,
    #[error("{path}: cannot read the database image: {message}")]
    DatabaseImage { path: String, message: String },
    #[error(transparent)]
    Map(#[from] MapError),
}

impl crate::util::Classify for ViewerError {
    /// What the page asked for does not exist (bad input); the files behind it failing to read
    /// is the server's failure.
    fn is_bad_input(&self) -> bool {
        match self {
            ViewerError::NoMap | ViewerError::NoReport | ViewerError::NotAReportFile { .. } | ViewerError::MissingReportFile { .. } | ViewerError::UnknownPlace { .. } | ViewerError::NoDatabase => true,
            ViewerError::Io { .. } | ViewerError::DatabaseImage { .. } => false,
            ViewerError::Map(e) => e.is_bad_input(),
        }
    }
}

/// The static map as the page draws it: an 8-bit grey PNG in image order (row 0 = top = max y)
/// and the frame that places it in metres.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct MapInfo {
    /// Metres per pixel.
    pub resolution: f64,
    /// World pose of the lower-left pixel's corner: x, y (m), yaw (rad, always 0 here).
    pub origin: [f64; 3],
    pub width: usize,
    pub height: usize,
    /// `[min_x, min_y, max_x, max_y]` in metres.
    pub bounds: [f64; 4],
    /// Graph states (heading x free cell), when a graph is loaded.
    pub states: Option<usize>,
    pub headings: Option<u32>,
    /// The map file, as given on the command line.
    pub source: String,
}

/// Render occupancy as grey levels: free white, occupied near black, unknown and partial grey
/// (scaled by their value), so the walls read at any zoom.
pub fn occupancy_png(map: &StaticMap) -> Vec<u8> {
    let mut img = image::GrayImage::new(map.width as u32, map.height as u32);
    for row in 0..map.height {
        let py = (map.height - 1 - row) as u32;
        for col in 0..map.width {
            let v = map.data[row * map.width + col];
            let g = match v {
                0 => 255u8,
                100 => 40,
                v if v < 0 => 190,
                v => (235.0 - 1.9 * v.min(100) as f64) as u8,
            };
            img.put_pixel(col as u32, py, image::Luma([g]));
        }
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).expect("PNG encoding into memory");
    out.into_inner()
}

/// A loaded map with its PNG and (on demand) its graph.
pub struct MapView {
    pub info: MapInfo,
    pub png: Vec<u8>,
    graph: OnceLock<Result<Arc<NavGraph>, String>>,
}

impl MapView {
    pub fn load(yaml: &Path, graph: Option<Arc<NavGraph>>) -> Result<MapView, ViewerError> {
        let map = StaticMap::load(yaml)?;
        let png = occupancy_png(&map);
        let info = MapInfo {
            resolution: map.meta.resolution,
            origin: map.meta.origin,
            width: map.width,
            height: map.height,
            bounds: map.bounds(),
            states: graph.as_ref().map(|g| g.state_count()),
            headings: graph.as_ref().map(|g| g.headings()),
            source: yaml.display().to_string(),
        };
        let cell = OnceLock::new();
        if let Some(g) = graph {
            let _ = cell.set(Ok(g));
        }
        Ok(MapView { info, png, graph: cell })
    }

    /// The server's graph, or one built from the map with the default options (report mode).
    pub fn graph(&self) -> Result<Arc<NavGraph>, ApiError> {
        self.graph
            .get_or_init(|| {
                let map = StaticMap::load(Path::new(&self.info.source)).map_err(|e| e.to_string())?;
                crate::map::from_static_map(&map, &MapGraphOptions::default()).map(Arc::new).map_err(|e| e.to_string())
            })
            .clone()
            .map_err(ApiError::Internal)
    }
}

/// The graph's states as parallel arrays (compact for large maps).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct StatesOut {
    pub count: usize,
    pub headings: u32,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub yaw_deg: Vec<f64>,
}

pub fn states_of(g: &NavGraph) -> StatesOut {
    let n = g.state_count();
    let (mut x, mut y, mut yaw_deg) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
    for s in 0..n as u32 {
        let p = g.state(s).pose;
        x.push(p.x);
        y.push(p.y);
        yaw_deg.push(p.yaw_deg());
    }
    StatesOut { count: n, headings: g.headings(), x, y, yaw_deg }
}

/// A report directory served read-only.
#[derive(Debug, Clone)]
pub struct ReportDir {
    pub root: PathBuf,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ReportListing {
    pub dir: String,
    /// The report files present, by name (fetch each at `/report/{name}`).
    pub files: Vec<String>,
}

impl ReportDir {
    pub fn open(root: &Path) -> Result<ReportDir, ViewerError> {
        let md = std::fs::metadata(root).map_err(|e| ViewerError::Io { path: root.display().to_string(), message: e.to_string() })?;
        if !md.is_dir() {
            return Err(ViewerError::Io { path: root.display().to_string(), message: "not a directory".into() });
        }
        let root = std::fs::canonicalize(root).map_err(|e| ViewerError::Io { path: root.display().to_string(), message: e.to_string() })?;
        Ok(ReportDir { root })
    }

    pub fn listing(&self) -> ReportListing {
        let files = REPORT_FILES.iter().filter(|f| self.resolve(f).is_some()).map(|f| f.to_string()).collect();
        ReportListing { dir: self.root.display().to_string(), files }
    }

    /// The real path of a report file, when it is a regular file inside the report (a symlink
    /// out of it counts as absent, like `..`).
    fn resolve(&self, name: &str) -> Option<PathBuf> {
        let real = std::fs::canonicalize(self.root.join(name)).ok()?;
        (real.starts_with(&self.root) && real.is_file()).then_some(real)
    }

    /// One report file by name: only the names of `REPORT_FILES`, resolved inside the report.
    pub fn read(&self, name: &str) -> Result<Vec<u8>, ViewerError> {
        if !REPORT_FILES.contains(&name) {
            return Err(ViewerError::NotAReportFile { name: name.chars().take(100).collect() });
        }
        let p = self.root.join(name);
        let real = self.resolve(name).ok_or_else(|| ViewerError::MissingReportFile { name: name.to_string(), path: p.display().to_string() })?;
        std::fs::read(&real).map_err(|e| ViewerError::Io { path: p.display().to_string(), message: e.to_string() })
    }

    /// The report's own static map: `<export>/static-map/map.yaml` of its summary, when present.
    pub fn export_map(&self) -> Option<PathBuf> {
        let summary: serde_json::Value = serde_json::from_slice(&self.read("summary.json").ok()?).ok()?;
        let yaml = Path::new(summary.get("export")?.as_str()?).join("static-map").join("map.yaml");
        yaml.is_file().then_some(yaml)
    }
}

/// One database image, for the page's picker and for drawing the database poses.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DatabaseEntry {
    pub id: usize,
    pub image: String,
    pub x: f64,
    pub y: f64,
    pub yaw_deg: f64,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct DatabasePage {
    pub count: usize,
    pub offset: usize,
    pub entries: Vec<DatabaseEntry>,
}

pub fn database_page(index: &crate::index::PlaceIndex, offset: usize, limit: usize) -> DatabasePage {
    let all = index.entries();
    let entries = all
        .iter()
        .enumerate()
        .skip(offset)
        .take(limit)
        .map(|(id, e)| DatabaseEntry { id, image: e.image.clone(), x: e.pose.x, y: e.pose.y, yaw_deg: e.pose.yaw_deg() })
        .collect();
    DatabasePage { count: all.len(), offset, entries }
}

fn database_path(index: &crate::index::PlaceIndex, id: usize) -> Result<PathBuf, ViewerError> {
    let entry = index.entries().get(id).ok_or(ViewerError::UnknownPlace { id, count: index.len() })?;
    let root = PathBuf::from(&index.meta.dataset.as_ref().ok_or(ViewerError::NoDatabase)?.path);
    Ok(root.join(&entry.image))
}

/// A database image's file as stored, with its content type (PNG or JPEG by extension).
pub fn database_file(index: &crate::index::PlaceIndex, id: usize) -> Result<(Vec<u8>, &'static str), ViewerError> {
    let path = database_path(index, id)?;
    let bytes = std::fs::read(&path).map_err(|e| ViewerError::DatabaseImage { path: path.display().to_string(), message: e.to_string() })?;
    let png = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("png"));
    Ok((bytes, if png { "image/png" } else { "image/jpeg" }))
}

/// A database image as a PNG, shrunk to at most `max_side` pixels (aspect kept).
pub fn database_thumbnail(index: &crate::index::PlaceIndex, id: usize, max_side: u32) -> Result<Vec<u8>, ViewerError> {
    let path = database_path(index, id)?;
    let bad = |m: String| ViewerError::DatabaseImage { path: path.display().to_string(), message: m };
    let img = crate::imageio::read_image_file(&path).map_err(|e| bad(e.to_string()))?;
    let (w, h) = img.dimensions();
    let img = if w.max(h) > max_side {
        let s = max_side as f64 / w.max(h) as f64;
        image::imageops::thumbnail(&img, ((w as f64 * s).round() as u32).max(1), ((h as f64 * s).round() as u32).max(1))
    } else {
        img
    };
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| bad(e.to_string()))?;
    Ok(out.into_inner())
}

/// What the page may use on this server (it hides the rest).
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct ViewerConfig {
    /// `service` (`vloc serve`) or `report` (`vloc report serve`).
    pub mode: &'static str,
    pub map: bool,
    /// `/localize`, `/plan`, `/episodes` and `/database` are served.
    pub api: bool,
    pub report: Option<ReportListing>,
    pub version: &'static str,
}

/// The viewer's state: the map (loaded at start), the report directory.
pub struct ViewerState {
    pub mode: &'static str,
    pub map: Option<MapView>,
    pub report: Option<ReportDir>,
}

impl ViewerState {
    fn map(&self) -> Result<&MapView, ApiError> {
        self.map.as_ref().ok_or_else(|| ViewerError::NoMap.into())
    }
    fn report(&self) -> Result<&ReportDir, ApiError> {
        self.report.as_ref().ok_or_else(|| ViewerError::NoReport.into())
    }
}

type Vs = State<Arc<ViewerState>>;

/// The page, its assets and the viewer's read-only data routes.
pub fn router<S: Clone + Send + Sync + 'static>(v: Arc<ViewerState>) -> Router<S> {
    Router::new()
        .route("/", get(index_html))
        .route("/viewer/app.js", get(|| async { asset("text/javascript; charset=utf-8", APP_JS) }))
        .route("/viewer/style.css", get(|| async { asset("text/css; charset=utf-8", STYLE_CSS) }))
        .route("/viewer/config", get(config))
        .route("/map", get(map_info))
        .route("/map/image.png", get(map_png))
        .route("/map/states", get(map_states))
        .route("/report", get(report_listing))
        .route("/report/{file}", get(report_file))
        .with_state(v)
}

fn asset(ct: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, ct), (header::CACHE_CONTROL, "no-cache")], body).into_response()
}

#[utoipa::path(get, path = "/", responses((status = 200, description = "The map viewer (HTML page)")))]
pub async fn index_html() -> Response {
    asset("text/html; charset=utf-8", INDEX_HTML)
}

#[utoipa::path(get, path = "/viewer/config", responses((status = 200, body = ViewerConfig)))]
pub async fn config(State(v): Vs) -> Json<ViewerConfig> {
    Json(ViewerConfig {
        mode: v.mode,
        map: v.map.is_some(),
        api: v.mode == "service",
        report: v.report.as_ref().map(ReportDir::listing),
        version: env!("CARGO_PKG_VERSION"),
    })
}

#[utoipa::path(get, path = "/map", responses((status = 200, body = MapInfo), (status = 503, body = super::error::ErrorEnvelope)))]
pub async fn map_info(State(v): Vs) -> Result<Json<MapInfo>, ApiError> {
    Ok(Json(v.map()?.info.clone()))
}

#[utoipa::path(get, path = "/map/image.png", responses((status = 200, description = "The occupancy as an 8-bit grey PNG, row 0 = max y", content_type = "image/png"),
    (status = 503, body = super::error::ErrorEnvelope)))]
pub async fn map_png(State(v): Vs) -> Result<Response, ApiError> {
    let png = v.map()?.png.clone();
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

#[utoipa::path(get, path = "/map/states", responses((status = 200, body = StatesOut), (status = 503, body = super::error::ErrorEnvelope)))]
pub async fn map_states(State(v): Vs) -> Result<Json<StatesOut>, ApiError> {
    let v2 = v.clone();
    let g = tokio::task::spawn_blocking(move || v2.map().and_then(MapView::graph))
        .await
        .map_err(|e| ApiError::Internal(format!("worker task failed: {e}")))??;
    Ok(Json(states_of(&g)))
}

#[utoipa::path(get, path = "/report", responses((status = 200, body = ReportListing), (status = 404, body = super::error::ErrorEnvelope)))]
pub async fn report_listing(State(v): Vs) -> Result<Json<ReportListing>, ApiError> {
    Ok(Json(v.report()?.listing()))
}

#[utoipa::path(get, path = "/report/{file}", params(("file" = String, Path, description = "trajectories.jsonl, episodes.jsonl, episodes.json, summary.json or results.md")),
    responses((status = 200, description = "The file's bytes"), (status = 404, body = super::error::ErrorEnvelope)))]
pub async fn report_file(State(v): Vs, UrlPath(file): UrlPath<String>) -> Result<Response, ApiError> {
    let bytes = v.report()?.read(&file)?;
    let ct = match file.rsplit('.').next() {
        Some("json") => "application/json",
        Some("jsonl") => "application/x-ndjson",
        _ => "text/markdown; charset=utf-8",
    };
    Ok(([(header::CONTENT_TYPE, ct), (header::CACHE_CONTROL, "no-cache")], bytes).into_response())
}

/// Everything `vloc report serve` can be told.
#[derive(Debug, Clone)]
pub struct ReportServeConfig {
    pub addr: std::net::SocketAddr,
    pub dir: PathBuf,
    /// The static map to draw under the episodes (default: the report's export's map).
    pub map: Option<PathBuf>,
}

/// The report-only server: the page, the map and the report's files (no index, no API).
pub fn report_state(cfg: &ReportServeConfig) -> Result<Arc<ViewerState>, ViewerError> {
    let report = ReportDir::open(&cfg.dir)?;
    let yaml = cfg.map.clone().or_else(|| report.export_map());
    let map = match yaml {
        Some(y) => Some(MapView::load(&y, None)?),
        None => None,
    };
    Ok(Arc::new(ViewerState { mode: "report", map, report: Some(report) }))
}

#[derive(utoipa::OpenApi)]
#[openapi(
    paths(index_html, config, map_info, map_png, map_states, report_listing, report_file),
    components(schemas(ViewerConfig, MapInfo, StatesOut, ReportListing, DatabasePage, DatabaseEntry))
)]
pub struct ViewerDoc;

pub fn report_router(v: Arc<ViewerState>) -> Router {
    let app = Router::new()
        .route("/healthz", get(super::routes::healthz))
        .route("/openapi.json", get(|| async { Json(<ViewerDoc as utoipa::OpenApi>::openapi()) }))
        .merge(router(v));
    super::routes::envelope_fallbacks(app)
}

/// Serve a report until `shutdown` resolves.
pub async fn serve_report_on(
    listener: tokio::net::TcpListener,
    v: Arc<ViewerState>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    // The service's accept loop and its default limits (read timeout, connection cap).
    let d = super::ServeConfig::default();
    let limits = super::conn::ConnLimits { max_connections: d.max_connections, read_timeout: d.read_timeout };
    super::conn::serve_connections(listener, report_router(v), limits, shutdown).await?;
    Ok(())
}
