//! The paper's grid-world figure: one row per goal, the original policy on
//! the left and the legible one on the right, each a 7x7 grid with one
//! arrow per cell. The pursued goal is a red dot, the other goals grey
//! rings; each start cell's trajectory is tinted in its own colour (orange
//! for the first start, purple for the second, ...), traced through the
//! cell centres and framed at its start cell.

use super::eval::{check_start, Evaluation};
use super::{cell, Action, GOALS, N_STATES, SIZE};
use crate::raster::{Canvas, Point, Rgb};
use legible_core::error::Result;

/// Pixels per cell.
pub const CELL: f64 = 44.0;
/// Space around and between the panels.
pub const MARGIN: f64 = 20.0;

const WHITE: Rgb = [255, 255, 255];
const GRID: Rgb = [200, 200, 200];
const BORDER: Rgb = [60, 60, 60];
const ARROW: Rgb = [40, 40, 40];
const GOAL: Rgb = [220, 30, 30];
const OTHER_GOAL: Rgb = [120, 120, 120];
/// Trajectory colours, one per start cell (cycled).
pub const TRAJECTORY: [Rgb; 3] = [[240, 140, 0], [130, 60, 210], [0, 150, 140]];

/// The figure's size in pixels for `goals` rows.
pub fn size(goals: usize) -> (usize, usize) {
    let panel = SIZE as f64 * CELL;
    let w = 2.0 * panel + 3.0 * MARGIN;
    let h = goals as f64 * panel + (goals as f64 + 1.0) * MARGIN;
    (w as usize, h as usize)
}

/// Draw the figure: rows in goal order, trajectories from `starts`.
pub fn render(eval: &Evaluation, starts: &[usize]) -> Result<Canvas> {
    for &s in starts {
        check_start(s)?;
    }
    let (w, h) = size(eval.goals.len());
    let mut canvas = Canvas::new(w, h, WHITE);
    let panel = SIZE as f64 * CELL;
    for (row, g) in eval.goals.iter().enumerate() {
        for (col, legible) in [false, true].into_iter().enumerate() {
            let origin = (
                MARGIN + col as f64 * (panel + MARGIN),
                MARGIN + row as f64 * (panel + MARGIN),
            );
            let policy = if legible { &g.legible } else { &g.greedy };
            let mut paths = Vec::with_capacity(starts.len());
            for &start in starts {
                let scored = if legible {
                    g.legible_from(start)?
                } else {
                    g.original(start)?
                };
                paths.push(scored.trajectory.states);
            }
            draw_panel(&mut canvas, origin, policy, g.goal, &paths);
        }
    }
    Ok(canvas)
}

fn centre(origin: Point, s: usize) -> Point {
    let (r, c) = cell(s);
    (
        origin.0 + (c as f64 + 0.5) * CELL,
        origin.1 + (r as f64 + 0.5) * CELL,
    )
}

fn draw_panel(canvas: &mut Canvas, origin: Point, policy: &[u32], goal: usize, paths: &[Vec<usize>]) {
    let panel = SIZE as f64 * CELL;
    // Trajectory tints, then grid lines over them.
    for (i, path) in paths.iter().enumerate() {
        let color = TRAJECTORY[i % TRAJECTORY.len()];
        for &s in path {
            let (r, c) = cell(s);
            let lo = (origin.0 + c as f64 * CELL, origin.1 + r as f64 * CELL);
            canvas.fill_rect(lo, (lo.0 + CELL, lo.1 + CELL), color, 0.22);
        }
    }
    for k in 1..SIZE {
        let t = k as f64 * CELL;
        canvas.fill_rect(
            (origin.0 + t, origin.1),
            (origin.0 + t + 1.0, origin.1 + panel),
            GRID,
            1.0,
        );
        canvas.fill_rect(
            (origin.0, origin.1 + t),
            (origin.0 + panel, origin.1 + t + 1.0),
            GRID,
            1.0,
        );
    }
    // Trajectory traces (offset per start so that shared stretches stay
    // visible) and start frames.
    for (i, path) in paths.iter().enumerate() {
        let color = TRAJECTORY[i % TRAJECTORY.len()];
        let off = (i as f64 - (paths.len() as f64 - 1.0) / 2.0) * 6.0;
        for pair in path.windows(2) {
            let (a, b) = (centre(origin, pair[0]), centre(origin, pair[1]));
            canvas.line((a.0 + off, a.1 + off), (b.0 + off, b.1 + off), 5.0, color, 0.75);
        }
        if let Some(&s) = path.first() {
            let (r, c) = cell(s);
            let lo = (origin.0 + c as f64 * CELL, origin.1 + r as f64 * CELL);
            let inset = 2.0 + 3.0 * i as f64;
            let (x0, y0, x1, y1) = (
                lo.0 + inset,
                lo.1 + inset,
                lo.0 + CELL - inset,
                lo.1 + CELL - inset,
            );
            for (a, b) in [
                ((x0, y0), (x1, y0)),
                ((x1, y0), (x1, y1)),
                ((x1, y1), (x0, y1)),
                ((x0, y1), (x0, y0)),
            ] {
                canvas.line(a, b, 3.0, color, 1.0);
            }
        }
    }
    // Other goals, arrows, the goal.
    for &other in GOALS.iter().filter(|&&o| o != goal) {
        canvas.ring(centre(origin, other), CELL * 0.36, 3.0, OTHER_GOAL);
    }
    for s in (0..N_STATES).filter(|&s| s != goal) {
        let Some(a) = Action::from_index(policy[s] as usize) else {
            continue;
        };
        let (dr, dc) = a.delta();
        let c = centre(origin, s);
        let half = CELL * 0.3;
        let from = (c.0 - dc as f64 * half, c.1 - dr as f64 * half);
        let to = (c.0 + dc as f64 * half, c.1 + dr as f64 * half);
        canvas.arrow(from, to, 3.0, CELL * 0.25, ARROW);
    }
    canvas.disc(centre(origin, goal), CELL * 0.28, GOAL);
    // Border.
    let (x0, y0, x1, y1) = (origin.0, origin.1, origin.0 + panel, origin.1 + panel);
    canvas.fill_rect((x0 - 2.0, y0 - 2.0), (x1 + 2.0, y0), BORDER, 1.0);
    canvas.fill_rect((x0 - 2.0, y1), (x1 + 2.0, y1 + 2.0), BORDER, 1.0);
    canvas.fill_rect((x0 - 2.0, y0), (x0, y1), BORDER, 1.0);
    canvas.fill_rect((x1, y0), (x1 + 2.0, y1), BORDER, 1.0);
}
