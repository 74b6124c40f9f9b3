//! `vloc plan`: the cheapest path between two poses on a ROS static map.

use crate::geometry::Pose;
use crate::map::MapGraphOptions;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    /// The ROS static map (map.yaml beside its PGM).
    #[arg(long)]
    pub map: PathBuf,
    /// Start pose X,Y,YAW (metres, metres, degrees CCW from +x).
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true, required_unless_present = "from_image", conflicts_with = "from_image")]
    pub from: Option<Pose>,
    /// Goal pose X,Y,YAW (metres, metres, degrees CCW from +x).
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true, required_unless_present = "to_image", conflicts_with = "to_image")]
    pub to: Option<Pose>,
    /// Start given as an image, localized against --index.
    #[arg(long, requires = "index")]
    pub from_image: Option<PathBuf>,
    /// Goal given as an image, localized against --index.
    #[arg(long, requires = "index")]
    pub to_image: Option<PathBuf>,
    /// Place index for --from-image / --to-image.
    #[arg(long)]
    pub index: Option<PathBuf>,
    /// Extractor weights for the index's model (default: the manifest's file).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Print {"from_state","to_state","actions","path","length_m"} as JSON.
    #[arg(long)]
    pub json: bool,
    /// Planning cell size in metres (default: the map's resolution).
    #[arg(long)]
    pub cell: Option<f64>,
    /// Robot radius in metres: keep this far from every non-free pixel (occupied, unknown and
    /// the map's edge). Default: 0.
    #[arg(long, default_value_t = 0.0)]
    pub robot_radius: f64,
    /// Inflation radius in metres applied to the occupied pixels, as Nav2's inflation layer does
    /// for the planner (unknown space is not inflated). Default: 0.
    #[arg(long, default_value_t = 0.0)]
    pub inflate: f64,
    /// Search: dijkstra (default) or astar (the same cost; ties may resolve differently).
    #[arg(long, value_enum, default_value = "dijkstra")]
    pub search: crate::plan::Search,
    /// Discrete headings: 4 or 8.
    #[arg(long, default_value_t = 4)]
    pub headings: u32,
    /// Leave out the backward action (the IG-Net action set).
    #[arg(long)]
    pub no_backward: bool,
    /// Cost of one turn in metres-equivalent (default: 5 % of a cell).
    #[arg(long)]
    pub turn_cost: Option<f64>,
}

/// Parse `X,Y,YAW` with YAW in degrees.
pub fn parse_pose(s: &str) -> Result<Pose, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>().map_err(|_| format!("'{t}' in '{s}' is not a number")))
        .collect::<Result<_, _>>()?;
    match v[..] {
        [x, y, yaw] if v.iter().all(|a| a.is_finite()) => Ok(Pose::from_degrees(x, y, 0.0, yaw)),
        _ => Err(format!("'{s}': expected X,Y,YAW (metres, metres, degrees)")),
    }
}

pub fn run(a: PlanArgs) -> anyhow::Result<()> {
    let opts = MapGraphOptions {
        cell_m: a.cell,
        robot_radius_m: a.robot_radius,
        inflate_m: a.inflate,
        headings: a.headings,
        backward: !a.no_backward,
        turn_cost: a.turn_cost,
    };
    // Image places are localized first (same extractor, index and estimator as `vloc localize`).
    let localizer = match &a.index {
        Some(dir) if a.from_image.is_some() || a.to_image.is_some() => {
            let opts = crate::localize::OpenOptions { weights: a.weights.clone(), ..Default::default() };
            Some(crate::localize::Localizer::open(dir, &opts)?)
        }
        _ => None,
    };
    let place = |pose: Option<Pose>, image: &Option<PathBuf>| -> anyhow::Result<Pose> {
        match (pose, image, &localizer) {
            (Some(p), _, _) => Ok(p),
            (None, Some(img), Some(l)) => {
                let e = l.localize_images(&[crate::index::load_rgb(img)?])?.remove(0);
                eprintln!("{}: localized at {} (score {:.3})", img.display(), e.pose, e.score);
                Ok(e.pose)
            }
            _ => Err(super::BadInput("give --from/--to poses, or images with --index".into()).into()),
        }
    };
    let from = place(a.from, &a.from_image)?;
    let to = place(a.to, &a.to_image)?;
    let map = crate::map::StaticMap::load(&a.map)?;
    let graph = crate::map::from_static_map(&map, &opts)?;
    // A localized goal is an estimate, not a chosen cell: snap it like the LB agent does.
    let to = if a.to.is_none() { graph.state(graph.snap(&to)?).pose } else { to };
    let (_, report) = crate::plan::plan_between_with(&graph, &from, &to, a.search)?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!("from state {} to state {}: {} actions, {:.3} m", report.from_state, report.to_state, report.actions.len(), report.length_m);
    println!("actions: {}", report.actions.join(" "));
    for p in &report.path {
        println!("  {:>8}  x {:>9.3}  y {:>9.3}  yaw {:>7.1} deg", p.state, p.x, p.y, p.yaw_deg);
    }
    Ok(())
}
