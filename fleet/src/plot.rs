//! `--plot FILE.png`: the paper's figures from a run — trajectories with starts, goals and the
//! arena (Figs. 1 and 3), and the minimum pairwise distance over time with the d_safe line
//! (Figs. 2 and 4) — side by side in one PNG.

use anyhow::anyhow;
use common::metrics::min_pairwise;
use common::Scenario;
use plotters::prelude::*;
use std::path::Path;

/// A robot's (or a series') colour: the fleet's one palette.
fn color(k: u32) -> RGBColor {
    let [r, g, b] = common::palette::robot_rgb(k);
    RGBColor(r, g, b)
}

/// Draws `trajectory` (poses per tick, robots in id order) of `scenario` into `path`.
///
/// Long, on purpose: plotters' builder calls for two charts, in drawing order.
pub fn plot_run(
    path: &Path,
    scenario: &Scenario,
    trajectory: &[Vec<[f64; 3]>],
) -> anyhow::Result<()> {
    let e = |e: &dyn std::fmt::Display| anyhow!("plot {}: {e}", path.display());
    let root = BitMapBackend::new(path, (1400, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let (left, right) = root.split_horizontally(640);
    let (a, b) = (scenario.arena.min, scenario.arena.max);
    let mut chart = ChartBuilder::on(&left)
        .caption(
            format!("{}: trajectories", scenario.name),
            ("sans-serif", 24),
        )
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(a[0]..b[0], a[1]..b[1])
        .map_err(|x| e(&x))?;
    chart
        .configure_mesh()
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(|x| e(&x))?;
    for (i, agent) in scenario.agents.iter().enumerate() {
        let c = color(agent.id);
        let line: Vec<(f64, f64)> = trajectory
            .iter()
            .filter_map(|poses| poses.get(i))
            .map(|p| (p[0], p[1]))
            .collect();
        chart
            .draw_series(LineSeries::new(line, c.stroke_width(2)))
            .map_err(|x| e(&x))?
            .label(format!("r{}", agent.id))
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
        chart
            .draw_series([Circle::new((agent.start[0], agent.start[1]), 5, c.filled())])
            .map_err(|x| e(&x))?;
        for w in &agent.route {
            chart
                .draw_series([Cross::new((w[0], w[1]), 7, c.stroke_width(2))])
                .map_err(|x| e(&x))?;
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|x| e(&x))?;

    let series: Vec<(f64, f64)> = trajectory
        .iter()
        .enumerate()
        .map(|(k, poses)| {
            let pos: Vec<[f64; 2]> = poses.iter().map(|p| [p[0], p[1]]).collect();
            (k as f64 * scenario.dt, min_pairwise(&pos).0)
        })
        .filter(|(_, d)| d.is_finite())
        .collect();
    let t_end = series.last().map_or(1.0, |s| s.0).max(scenario.dt);
    let d_top = series.iter().map(|s| s.1).fold(scenario.d_safe, f64::max) * 1.1;
    let mut chart = ChartBuilder::on(&right)
        .caption("minimum pairwise distance", ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d(0.0..t_end, 0.0..d_top)
        .map_err(|x| e(&x))?;
    chart
        .configure_mesh()
        .x_desc("time (s)")
        .y_desc("distance (m)")
        .draw()
        .map_err(|x| e(&x))?;
    chart
        .draw_series(LineSeries::new(series, BLUE.stroke_width(2)))
        .map_err(|x| e(&x))?
        .label("min distance")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .draw_series(DashedLineSeries::new(
            vec![(0.0, scenario.d_safe), (t_end, scenario.d_safe)],
            10,
            6,
            RED.stroke_width(2),
        ))
        .map_err(|x| e(&x))?
        .label(format!("d_safe = {} m", scenario.d_safe))
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|x| e(&x))?;
    root.present().map_err(|x| e(&x))?;
    Ok(())
}

/// Parses a trace CSV (`tick,id,x,y,theta`) back into poses per tick, robots in id order.
pub fn trajectory_from_csv(text: &str) -> anyhow::Result<Vec<Vec<[f64; 3]>>> {
    let mut out: Vec<Vec<[f64; 3]>> = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 5 {
            anyhow::bail!("trace line {}: expected 5 fields", n + 1);
        }
        let tick: usize = f[0].parse()?;
        let pose = [f[2].parse()?, f[3].parse()?, f[4].parse()?];
        if out.len() <= tick {
            out.resize(tick + 1, Vec::new());
        }
        out[tick].push(pose);
    }
    Ok(out)
}

/// `fleet bench --png`: success % (left) and median makespan / straight-line bound (right)
/// against N, one line per (suite, controller).
pub fn plot_bench(path: &Path, rows: &[crate::bench::SuiteRow]) -> anyhow::Result<()> {
    let e = |e: &dyn std::fmt::Display| anyhow!("plot {}: {e}", path.display());
    let root = BitMapBackend::new(path, (1400, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let (left, right) = root.split_horizontally(700);
    // Rows of sized suites, plus circles (one scene per N, its N in the scene name).
    // (label, [(N, success %, median makespan ratio)])
    type Line = (String, Vec<(f64, f64, f64)>);
    let mut lines: Vec<Line> = Vec::new();
    for r in rows.iter().filter(|r| r.agents > 0) {
        let key = format!("{} {}", r.suite, r.controller);
        let point = (r.agents as f64, r.success_pct, r.median_ratio);
        match lines.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(point),
            None => lines.push((key, vec![point])),
        }
    }
    let max_n = lines
        .iter()
        .flat_map(|(_, v)| v.iter().map(|p| p.0))
        .fold(8.0, f64::max);
    let max_ratio = lines
        .iter()
        .flat_map(|(_, v)| v.iter().map(|p| p.2))
        .filter(|v| v.is_finite())
        .fold(1.5, f64::max);
    for (area, title, ymax, pick) in [
        (&left, "success (%)", 105.0, 1usize),
        (
            &right,
            "median makespan / straight-line bound",
            max_ratio * 1.1,
            2,
        ),
    ] {
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 22))
            .margin(15)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(0.0..max_n * 1.05, 0.0..ymax)
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .x_desc("robots")
            .draw()
            .map_err(|x| e(&x))?;
        for (k, (label, pts)) in lines.iter().enumerate() {
            let c = color(k as u32);
            let dashed = label.ends_with("orca");
            let data: Vec<(f64, f64)> = pts
                .iter()
                .map(|p| (p.0, if pick == 1 { p.1 } else { p.2 }))
                .filter(|p| p.1.is_finite())
                .collect();
            let style = c.stroke_width(if dashed { 1 } else { 3 });
            chart
                .draw_series(LineSeries::new(data.clone(), style))
                .map_err(|x| e(&x))?
                .label(label.clone())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], style));
            chart
                .draw_series(data.iter().map(|p| Circle::new(*p, 4, c.filled())))
                .map_err(|x| e(&x))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerLeft)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|x| e(&x))?;
    }
    root.present().map_err(|x| e(&x))?;
    Ok(())
}
