//! The paper's grid-world figure: one row per goal, the original policy on
//! the left and the legible one on the right, each a 7x7 grid with one
//! arrow per cell, column and row numbers on its axes. The pursued goal is
//! a red dot, the other goals grey rings; each start cell's trajectory is
//! tinted in its own colour (orange for the first start, purple for the
//! second, ...), traced through the cell centres and framed at its start
//! cell. A title names alpha and the observer; a legend under the panels
//! says what each mark is.

use plotters::prelude::*;

use super::eval::{check_start, Evaluation};
use super::{cell, cell_name, Action, GOALS, N_STATES, SIZE};
use crate::plot::{centred, left, text, Area, DrawResult, Image};
use legible_head::ObserverModel;
use legible_policy::Result;

/// Pixels per cell.
pub const CELL: u32 = 44;
/// Space around the figure.
pub const MARGIN: u32 = 16;
/// Height of the title row.
pub const TITLE: u32 = 48;
/// Height of each panel's caption, above it.
pub const CAPTION: u32 = 28;
/// Width of each panel's row axis (numbers and "row"), left of it.
pub const ROW_AXIS: u32 = 46;
/// Height of each panel's column axis (numbers and "column"), under it.
pub const COLUMN_AXIS: u32 = 42;
/// Space between the two panels of a row.
pub const GAP: u32 = 30;
/// Height of the legend under the panels.
pub const LEGEND: u32 = 64;

const GRID: RGBColor = RGBColor(200, 200, 200);
const BORDER: RGBColor = RGBColor(60, 60, 60);
const ARROW: RGBColor = RGBColor(40, 40, 40);
/// The pursued goal's dot.
pub const GOAL: RGBColor = RGBColor(220, 30, 30);
const OTHER_GOAL: RGBColor = RGBColor(120, 120, 120);
/// Trajectory colours, one per start cell (cycled).
pub const TRAJECTORY: [RGBColor; 3] = [
    RGBColor(240, 140, 0),
    RGBColor(130, 60, 210),
    RGBColor(0, 150, 140),
];

const PANEL: u32 = SIZE as u32 * CELL;

/// The figure's size in pixels for `goals` rows.
pub fn size(goals: usize) -> (u32, u32) {
    let w = 2 * MARGIN + 2 * (ROW_AXIS + PANEL) + GAP;
    let h = TITLE + goals as u32 * (CAPTION + PANEL + COLUMN_AXIS) + LEGEND + MARGIN;
    (w, h)
}

/// The pixel at the centre of cell `state` in the panel of goal row `row`,
/// column `panel` (0 original, 1 legible).
pub fn cell_centre(row: usize, panel: usize, state: usize) -> (u32, u32) {
    let (x0, y0) = panel_origin(row, panel);
    let (r, c) = cell(state);
    (x0 + c as u32 * CELL + CELL / 2, y0 + r as u32 * CELL + CELL / 2)
}

/// The top-left pixel of a panel's grid.
fn panel_origin(row: usize, panel: usize) -> (u32, u32) {
    let x = MARGIN + panel as u32 * (ROW_AXIS + PANEL + GAP) + ROW_AXIS;
    let y = TITLE + row as u32 * (CAPTION + PANEL + COLUMN_AXIS) + CAPTION;
    (x, y)
}

fn observer_text(o: ObserverModel) -> String {
    match o {
        ObserverModel::Boltzmann { tau } => format!("Boltzmann observer τ = {tau}"),
        ObserverModel::EpsilonGreedy { eps } => format!("ε-greedy observer ε = {eps}"),
        ObserverModel::Greedy => "greedy observer".to_string(),
    }
}

/// Draw the figure: rows in goal order, trajectories from `starts`.
pub fn render(eval: &Evaluation, starts: &[usize]) -> Result<Image> {
    for &s in starts {
        check_start(s)?;
    }
    let mut panels = Vec::new();
    for g in &eval.goals {
        for legible in [false, true] {
            let mut paths = Vec::with_capacity(starts.len());
            for &start in starts {
                let scored = if legible {
                    g.legible_from(start)?
                } else {
                    g.original(start)?
                };
                paths.push(scored.trajectory.states);
            }
            panels.push((g, legible, paths));
        }
    }
    let alpha = eval.head.alpha();
    let (w, h) = size(eval.goals.len());
    Image::draw(w, h, |root| {
        let title = format!(
            "Grid world: original and legible policy of each goal (α = {alpha}, {})",
            observer_text(eval.head.observer())
        );
        root.draw(&Text::new(
            title,
            ((w / 2) as i32, (TITLE / 2) as i32),
            centred(text(18.0, BLACK)),
        ))?;
        for (k, (g, legible, paths)) in panels.iter().enumerate() {
            let (row, col) = (k / 2, k % 2);
            let policy = if *legible { &g.legible } else { &g.greedy };
            let caption = if *legible {
                format!("{}, goal {}: legible (α = {alpha})", g.name, cell_name(g.goal))
            } else {
                format!("{}, goal {}: original", g.name, cell_name(g.goal))
            };
            let (x0, y0) = panel_origin(row, col);
            let centre = ((x0 + PANEL / 2) as i32, (y0 - CAPTION / 2) as i32);
            root.draw(&Text::new(caption, centre, centred(text(16.0, BLACK))))?;
            // The panel with its axes: the label areas lie left of and
            // under the grid, so the grid is exactly PANEL pixels square.
            let area = root
                .clone()
                .shrink((x0 - ROW_AXIS, y0), (ROW_AXIS + PANEL, PANEL + COLUMN_AXIS));
            draw_panel(&area, policy, g.goal, paths)?;
        }
        let (_, legend_top) = panel_origin(eval.goals.len(), 0);
        draw_legend(root, legend_top - CAPTION, starts)
    })
}

/// Plot coordinates of a state's centre: column right, row down (plotters'
/// y grows upwards, so `y = 6 - row`).
fn at(state: usize) -> (f64, f64) {
    let (r, c) = cell(state);
    (c as f64, (SIZE - 1 - r) as f64)
}

fn draw_panel(area: &Area, policy: &[u32], goal: usize, paths: &[Vec<usize>]) -> DrawResult {
    let last = (SIZE - 1) as f64;
    let mut chart = ChartBuilder::on(area)
        .x_label_area_size(COLUMN_AXIS)
        .y_label_area_size(ROW_AXIS)
        .build_cartesian_2d(-0.5..last + 0.5, -0.5..last + 0.5)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(SIZE)
        .y_labels(SIZE)
        .x_label_formatter(&|x| format!("{}", x.round() as i64))
        .y_label_formatter(&|y| format!("{}", SIZE as i64 - 1 - y.round() as i64))
        .x_desc("column")
        .y_desc("row")
        .label_style(text(13.0, BLACK))
        .axis_desc_style(text(14.0, BLACK))
        .draw()?;
    let square = |(x, y): (f64, f64), inset: f64| {
        [
            (x - 0.5 + inset, y - 0.5 + inset),
            (x + 0.5 - inset, y + 0.5 - inset),
        ]
    };
    // Trajectory tints, then grid lines over them.
    for (i, path) in paths.iter().enumerate() {
        let color = TRAJECTORY[i % TRAJECTORY.len()].mix(0.22).filled();
        chart.draw_series(path.iter().map(|&s| Rectangle::new(square(at(s), 0.0), color)))?;
    }
    for k in 1..SIZE {
        let t = k as f64 - 0.5;
        chart.draw_series([
            PathElement::new(vec![(t, -0.5), (t, last + 0.5)], GRID),
            PathElement::new(vec![(-0.5, t), (last + 0.5, t)], GRID),
        ])?;
    }
    // Trajectory traces (offset per start so that shared stretches stay
    // visible) and start frames.
    for (i, path) in paths.iter().enumerate() {
        let color = TRAJECTORY[i % TRAJECTORY.len()];
        let off = (i as f64 - (paths.len() as f64 - 1.0) / 2.0) * 0.14;
        let trace: Vec<(f64, f64)> = path
            .iter()
            .map(|&s| at(s))
            .map(|(x, y)| (x + off, y - off))
            .collect();
        chart.draw_series([PathElement::new(trace, color.mix(0.75).stroke_width(5))])?;
        if let Some(&s) = path.first() {
            let frame = square(at(s), 0.05 + 0.07 * i as f64);
            chart.draw_series([Rectangle::new(frame, color.stroke_width(3))])?;
        }
    }
    // Other goals, arrows, the goal, the border.
    let ring = (CELL as f64 * 0.36) as i32;
    for &other in GOALS.iter().filter(|&&o| o != goal) {
        chart.draw_series([Circle::new(at(other), ring, OTHER_GOAL.stroke_width(3))])?;
    }
    for s in (0..N_STATES).filter(|&s| s != goal) {
        let Some(a) = Action::from_index(policy[s] as usize) else {
            continue;
        };
        let (dr, dc) = a.delta();
        let (ux, uy) = (dc as f64, -(dr as f64));
        let (cx, cy) = at(s);
        let (half, head, wide) = (0.3, 0.25, 0.15);
        let tip = (cx + ux * half, cy + uy * half);
        let base = (tip.0 - ux * head, tip.1 - uy * head);
        chart.draw_series([PathElement::new(
            vec![(cx - ux * half, cy - uy * half), base],
            ARROW.stroke_width(3),
        )])?;
        let sides = [
            (base.0 - uy * wide, base.1 + ux * wide),
            (base.0 + uy * wide, base.1 - ux * wide),
        ];
        chart.draw_series([Polygon::new(vec![tip, sides[0], sides[1]], ARROW.filled())])?;
    }
    chart.draw_series([Circle::new(at(goal), (CELL as f64 * 0.28) as i32, GOAL.filled())])?;
    chart.draw_series([Rectangle::new(
        [(-0.5, -0.5), (last + 0.5, last + 0.5)],
        BORDER.stroke_width(2),
    )])?;
    Ok(())
}

/// One line of marks and their meaning, from `left` at height `top`.
fn draw_legend(root: &Area, top: u32, starts: &[usize]) -> DrawResult {
    let y = (top + LEGEND / 2) as i32;
    let label = |s: &str, x: i32| Text::new(s.to_string(), (x, y), left(text(14.0, BLACK)));
    let mut x = MARGIN as i32 + 8;
    root.draw(&Circle::new((x + 8, y), 8, GOAL.filled()))?;
    root.draw(&label("pursued goal", x + 22))?;
    x += 130;
    root.draw(&Circle::new((x + 10, y), 10, OTHER_GOAL.stroke_width(3)))?;
    root.draw(&label("other goals", x + 26))?;
    x += 125;
    root.draw(&PathElement::new(
        vec![(x, y), (x + 20, y)],
        ARROW.stroke_width(3),
    ))?;
    root.draw(&Polygon::new(
        vec![(x + 28, y), (x + 18, y - 6), (x + 18, y + 6)],
        ARROW.filled(),
    ))?;
    root.draw(&label("action", x + 34))?;
    x += 95;
    for (i, &s) in starts.iter().enumerate() {
        let color = TRAJECTORY[i % TRAJECTORY.len()];
        root.draw(&PathElement::new(
            vec![(x, y), (x + 24, y)],
            color.mix(0.75).stroke_width(5),
        ))?;
        root.draw(&label(&format!("from {}", cell_name(s)), x + 30))?;
        x += 110;
    }
    Ok(())
}
