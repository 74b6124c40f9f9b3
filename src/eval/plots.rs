//! PNG plots of a comparison run (plotters, bitmap backend, PNG encoded with the `image` crate):
//! per agent its trajectories over the export's static map (start, goal, path, re-plan points),
//! and a bar chart of SR and SPL per difficulty bin for every agent with 95 % interval whiskers.
//! Drawn through `crate::plot` (the font, PNG encoding, atomic writes).

use super::episodes::Difficulty;
use super::nav::{NavRun, Protocol};
use super::summary::{file_stem, AgentSummary};
use super::stats::Interval;
use super::EvalError;
use crate::map::StaticMap;
use plotters::prelude::*;
use std::path::Path;

fn plot_err(e: crate::plot::PlotError) -> EvalError {
    EvalError::Plot { path: e.path, message: e.message }
}

/// Draw into an RGB buffer with `f`, then encode it as PNG at `path` (see [`crate::plot`]).
fn render(path: &Path, size: (u32, u32), f: impl FnOnce(DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<(), String>) -> Result<(), EvalError> {
    crate::plot::render_png(path, size, f).map_err(plot_err)
}

/// Every plot of the run into `dir`.
pub fn write_all(run: &NavRun, sums: &[AgentSummary], dir: &Path) -> Result<(), EvalError> {
    let yaml = Path::new(&run.export_dir).join("static-map").join("map.yaml");
    let map = StaticMap::load(&yaml)?;
    for agent in &run.agents {
        trajectories(run, agent, &map, &dir.join(format!("trajectories-{}.png", file_stem(agent))))?;
        if let Some(r) = median_graph_episode(run, agent) {
            episode_graph(run, r, &map, &dir.join(format!("graph-{}.png", file_stem(agent))))?;
        }
    }
    bars(run, sums, &dir.join("sr_spl.png"))
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// One agent's episodes over the static map: paths (solid = success, faint = failure), starts
/// (green circles), goals (red crosses) and the true poses of its re-plans (small black dots).
fn trajectories(run: &NavRun, agent: &str, map: &StaticMap, path: &Path) -> Result<(), EvalError> {
    let [x0, y0, x1, y1] = map.bounds();
    let (wm, hm) = (x1 - x0, y1 - y0);
    // About 900 px on the long side, whatever the map size.
    let scale = 900.0 / wm.max(hm).max(1.0);
    let (w, h) = ((wm * scale) as u32 + 80, (hm * scale) as u32 + 110);
    let rows: Vec<_> = run.results.iter().filter(|r| r.agent == agent).collect();
    let ok = rows.iter().filter(|r| r.outcome.success).count();
    let title = format!("{agent}: {} episodes, {ok} successful ({} protocol)", rows.len(), run.settings.protocol.as_str());
    render(path, (w, h), |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(10)
            .margin_bottom(28)
            .x_label_area_size(30)
            .y_label_area_size(40)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(|e| e.to_string())?;
        chart.configure_mesh().disable_mesh().x_desc("x (m)").y_desc("y (m)").label_style(("sans-serif", 12)).draw().map_err(|e| e.to_string())?;
        draw_map(&mut chart, map)?;
        for (i, r) in rows.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let style = if r.outcome.success { color.stroke_width(2) } else { color.mix(0.35).stroke_width(1) };
            chart.draw_series(LineSeries::new(r.trajectory.iter().map(|p| (p[0], p[1])), style)).map_err(|e| e.to_string())?;
            chart
                .draw_series(r.replans.iter().map(|p| Circle::new((p.truth[0], p.truth[1]), 2, BLACK.filled())))
                .map_err(|e| e.to_string())?;
        }
        for ep in &run.set.episodes {
            let (sx, sy) = (ep.start_position[0], ep.start_position[1]);
            let (gx, gy) = (ep.goals[0].position[0], ep.goals[0].position[1]);
            chart.draw_series([Circle::new((sx, sy), 4, GREEN.filled())]).map_err(|e| e.to_string())?;
            chart.draw_series([Cross::new((gx, gy), 5, RED.stroke_width(2))]).map_err(|e| e.to_string())?;
        }
        root.draw(&Text::new(
            "green = start, red cross = goal, black dots = re-plans, faint path = failure",
            (10, h as i32 - 16),
            ("sans-serif", 13),
        ))
        .map_err(|e| e.to_string())?;
        Ok(())
    })
}

type MapChart<'a, 'b> = ChartContext<'a, BitMapBackend<'b>, Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>>;

/// The static map's occupied (dark) and unknown (light) cells.
fn draw_map(chart: &mut MapChart, map: &StaticMap) -> Result<(), String> {
    let [x0, y0, _, _] = map.bounds();
    let res = map.meta.resolution;
    let cells = (0..map.height).flat_map(|r| (0..map.width).map(move |c| (c, r)));
    chart
        .draw_series(cells.filter_map(|(c, r)| {
            let v = map.data[r * map.width + c];
            let color = match v {
                0 => return None,
                v if v < 0 => RGBColor(215, 215, 215),
                _ => RGBColor(90, 90, 90),
            };
            let (cx, cy) = (x0 + c as f64 * res, y0 + r as f64 * res);
            Some(Rectangle::new([(cx, cy), (cx + res, cy + res)], color.filled()))
        }))
        .map_err(|e| e.to_string())?;
    Ok(())
}

/// The agent's episode whose graph memory has the median count of nodes made by its own views
/// (the first such in the set's order): a representative graph, not the emptiest or fullest.
fn median_graph_episode<'a>(run: &'a NavRun, agent: &str) -> Option<&'a super::nav::EpisodeResult> {
    let made = |r: &super::nav::EpisodeResult| r.graph.as_ref().map(|g| g.loaded.iter().filter(|l| !**l).count());
    let mut counts: Vec<usize> = run.results.iter().filter(|r| r.agent == agent).filter_map(made).collect();
    if counts.is_empty() {
        return None;
    }
    counts.sort_unstable();
    let m = counts[(counts.len() - 1) / 2];
    run.results.iter().find(|r| r.agent == agent && made(r) == Some(m))
}

/// One episode of an agent with a graph memory (`median_graph_episode`), two panels over the static map: the trajectory (left), and the graph's nodes at
/// the true poses of the views that made them, pre-loaded ones at their training poses, with
/// the edges (right).
fn episode_graph(run: &NavRun, r: &super::nav::EpisodeResult, map: &StaticMap, path: &Path) -> Result<(), EvalError> {
    let g = r.graph.as_ref().expect("caller checked");
    let [x0, y0, x1, y1] = map.bounds();
    let (wm, hm) = (x1 - x0, y1 - y0);
    let scale = 600.0 / wm.max(hm).max(1.0);
    let (pw, ph) = ((wm * scale) as u32 + 70, (hm * scale) as u32 + 100);
    let ep = run.set.episodes.iter().find(|e| e.episode_id == r.episode_id);
    let made = g.loaded.iter().filter(|l| !**l).count();
    let pre = g.loaded.len() - made;
    render(path, (2 * pw, ph + 30), |root| {
        let (left, right) = root.split_horizontally(pw);
        let outcome = if r.outcome.success { "success" } else { "failure" };
        let titles = [
            format!("{}: episode {} ({outcome}, {} steps)", r.agent, r.episode_id, r.actions.len()),
            format!("graph memory, th {:.2}: {made} nodes from its views{}, {} edges", g.th, if pre > 0 { format!(" + {pre} pre-loaded") } else { String::new() }, g.edges.len()),
        ];
        for (k, (area, title)) in [left, right].into_iter().zip(titles).enumerate() {
            let mut chart = ChartBuilder::on(&area)
                .caption(title, ("sans-serif", 15))
                .margin(8)
                .margin_bottom(30)
                .x_label_area_size(28)
                .y_label_area_size(36)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|e| e.to_string())?;
            chart.configure_mesh().disable_mesh().x_desc("x (m)").y_desc("y (m)").label_style(("sans-serif", 11)).draw().map_err(|e| e.to_string())?;
            draw_map(&mut chart, map)?;
            let traj_style = if k == 0 { PALETTE[0].stroke_width(2) } else { PALETTE[0].mix(0.25).stroke_width(1) };
            chart.draw_series(LineSeries::new(r.trajectory.iter().map(|p| (p[0], p[1])), traj_style)).map_err(|e| e.to_string())?;
            if k == 1 {
                let at = |i: u32| g.nodes.get(i as usize).copied().filter(|p| p[0].is_finite());
                chart
                    .draw_series(g.edges.iter().filter_map(|&(a, b)| Some(PathElement::new(vec![(at(a)?[0], at(a)?[1]), (at(b)?[0], at(b)?[1])], BLACK.mix(0.6).stroke_width(1)))))
                    .map_err(|e| e.to_string())?;
                chart
                    .draw_series(g.nodes.iter().zip(&g.loaded).filter(|(p, _)| p[0].is_finite()).map(|(p, l)| {
                        let c = if *l { PALETTE[4] } else { PALETTE[1] };
                        Circle::new((p[0], p[1]), 4, c.filled())
                    }))
                    .map_err(|e| e.to_string())?;
            }
            if let Some(ep) = ep {
                let (gx, gy) = (ep.goals[0].position[0], ep.goals[0].position[1]);
                chart.draw_series([Circle::new((ep.start_position[0], ep.start_position[1]), 5, GREEN.filled())]).map_err(|e| e.to_string())?;
                chart.draw_series([Cross::new((gx, gy), 6, RED.stroke_width(2))]).map_err(|e| e.to_string())?;
            }
        }
        root.draw(&Text::new(
            "green = start, red cross = goal, blue = path; orange = nodes made by the episode's views (at their true poses), purple = pre-loaded training views, black = edges",
            (10, ph as i32 + 8),
            ("sans-serif", 13),
        ))
        .map_err(|e| e.to_string())?;
        Ok(())
    })
}

/// One bar pair: SR and SPL with their intervals.
type Bar = ((f64, Option<Interval>), (f64, Option<Interval>));

/// SR and SPL per bin (IG-Net) or overall (Rosano), grouped by agent, each bar with a whisker
/// over its 95 % interval (Wilson for SR, bootstrap for SPL).
fn bars(run: &NavRun, sums: &[AgentSummary], path: &Path) -> Result<(), EvalError> {
    let of = |g: &super::metrics::Aggregate| ((g.sr, g.sr_ci), (g.spl, g.spl_ci));
    let groups: Vec<(String, Vec<Bar>)> = match run.settings.protocol {
        Protocol::Ignet => Difficulty::ALL.iter().map(|b| (b.as_str().to_string(), sums.iter().map(|a| of(&a.bins[b.as_str()])).collect())).collect(),
        Protocol::Rosano => vec![(
            "all".into(),
            sums.iter()
                .map(|a| {
                    let sr = a.rosano.as_ref().map_or((0.0, None), |r| (r.sr, r.sr_ci));
                    (sr, (a.all.spl, a.all.spl_ci))
                })
                .collect(),
        )],
    };
    let n_agents = sums.len().max(1);
    let slot = 0.8 / n_agents as f64;
    let names: Vec<String> = groups.iter().map(|g| g.0.clone()).collect();
    render(path, (900, 520), |root| {
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("SR (solid) and SPL (light) per bin, 95 % intervals, {} protocol", run.settings.protocol.as_str()), ("sans-serif", 20))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(-0.5..(groups.len() as f64 - 0.5), 0.0..1.05)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .y_max_light_lines(1)
            .x_labels(groups.len() * 2 + 1)
            .x_label_formatter(&|x| {
                let k = x.round();
                if (x - k).abs() < 1e-6 && k >= 0.0 && (k as usize) < names.len() {
                    names[k as usize].clone()
                } else {
                    String::new()
                }
            })
            .y_desc("rate")
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(|e| e.to_string())?;
        for (gi, (_, vals)) in groups.iter().enumerate() {
            for (ai, &((sr, sr_ci), (spl, spl_ci))) in vals.iter().enumerate() {
                let color = PALETTE[ai % PALETTE.len()];
                let left = gi as f64 - 0.4 + ai as f64 * slot;
                let mid = left + slot / 2.0;
                let right = left + slot * 0.95;
                chart.draw_series([Rectangle::new([(left, 0.0), (mid, sr)], color.filled())]).map_err(|e| e.to_string())?;
                chart.draw_series([Rectangle::new([(mid, 0.0), (right, spl)], color.mix(0.4).filled())]).map_err(|e| e.to_string())?;
                for (x, ci) in [((left + mid) / 2.0, sr_ci), ((mid + right) / 2.0, spl_ci)] {
                    let Some(ci) = ci else { continue };
                    let cap = slot * 0.12;
                    let lines = [
                        vec![(x, ci.lo), (x, ci.hi)],
                        vec![(x - cap, ci.lo), (x + cap, ci.lo)],
                        vec![(x - cap, ci.hi), (x + cap, ci.hi)],
                    ];
                    chart.draw_series(lines.into_iter().map(|l| PathElement::new(l, BLACK.stroke_width(1)))).map_err(|e| e.to_string())?;
                }
            }
        }
        for (ai, a) in sums.iter().enumerate() {
            let color = PALETTE[ai % PALETTE.len()];
            chart
                .draw_series([Rectangle::new([(0.0, 0.0), (0.0, 0.0)], color.filled())])
                .map_err(|e| e.to_string())?
                .label(a.agent.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], color.filled()));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 13))
            .draw()
            .map_err(|e| e.to_string())?;
        Ok(())
    })
}
