//! `vloc plan`: the cheapest path between two poses on a ROS static map.

use crate::geometry::Pose;
use crate::map::MapGraphOptions;
use crate::plan::plan_on_map;
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct PlanArgs {
    /// The ROS static map (map.yaml beside its PGM).
    #[arg(long)]
    pub map: PathBuf,
    /// Start pose X,Y,YAW (metres, metres, degrees CCW from +x).
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    pub from: Pose,
    /// Goal pose X,Y,YAW (metres, metres, degrees CCW from +x).
    #[arg(long, value_parser = parse_pose, allow_hyphen_values = true)]
    pub to: Pose,
    /// Print {"from_state","to_state","actions","path","length_m"} as JSON.
    #[arg(long)]
    pub json: bool,
    /// Planning cell size in metres (default: the map's resolution).
    #[arg(long)]
    pub cell: Option<f64>,
    /// Inflate obstacles by this radius in metres (default: no inflation).
    #[arg(long, default_value_t = 0.0)]
    pub robot_radius: f64,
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
        headings: a.headings,
        backward: !a.no_backward,
        turn_cost: a.turn_cost,
    };
    let (_, report) = plan_on_map(&a.map, &opts, &a.from, &a.to)?;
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
