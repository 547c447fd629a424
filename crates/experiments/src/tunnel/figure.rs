//! The paper's qualitative figure: one sampled tunnel, the agent's
//! trajectories over many trials drawn on it, one PNG per `alpha`. Red is
//! the pursued colour, blue / green / purple the others, brown the
//! obstacles; each cell the agent passed through gets a yellow mark whose
//! strength is the fraction of trials that passed there. The tunnel is
//! drawn in strips of [`STRIP`] columns, one under the other, so a
//! 200-column tunnel is readable at its cells' size; a title says what was
//! run, the axes number columns and rows, a legend names the colours.

use std::path::{Path, PathBuf};

use plotters::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::env::Tunnel;
use super::eval::{head_for, observer, rollout, EvalConfig, PURSUED};
use super::report::actions;
use crate::plot::{centred, left, text, Area, DrawResult, Image};
use legible_head::ObserverModel;
use legible_policy::PolicySet;
use legible_policy::{Error, Result};

/// Columns per strip.
pub const STRIP: usize = 100;
/// Pixels per cell.
pub const CELL: u32 = 12;
/// Space around the figure.
pub const MARGIN: u32 = 16;
/// Height of the two title lines.
pub const TITLE: u32 = 64;
/// Width of the row axis, left of each strip.
pub const ROW_AXIS: u32 = 52;
/// Height of the column axis, under each strip.
pub const COLUMN_AXIS: u32 = 40;
/// Space under each strip's axis.
pub const GAP: u32 = 8;
/// Height of the legend.
pub const LEGEND: u32 = 44;

const BACKGROUND: RGBColor = RGBColor(245, 245, 240);
/// The obstacles' colour.
pub const OBSTACLE: RGBColor = RGBColor(130, 75, 35);
/// Colour `c`'s cells (the pursued colour, 0, is red).
pub const COLORS: [RGBColor; 4] = [
    RGBColor(215, 50, 50),
    RGBColor(90, 130, 225),
    RGBColor(80, 180, 110),
    RGBColor(165, 110, 205),
];
const TRAIL: RGBColor = RGBColor(255, 210, 0);
const NAMES: [&str; 4] = ["red", "blue", "green", "purple"];

fn mix(a: RGBColor, b: RGBColor, f: f64) -> RGBColor {
    let m = |x: u8, y: u8| (x as f64 * (1.0 - f) + y as f64 * f).round() as u8;
    RGBColor(m(a.0, b.0), m(a.1, b.1), m(a.2, b.2))
}

/// The figure's size in pixels for a tunnel of `length` x `width` cells.
pub fn size(length: usize, width: usize) -> (u32, u32) {
    let strips = length.div_ceil(STRIP) as u32;
    let w = 2 * MARGIN + ROW_AXIS + STRIP.min(length) as u32 * CELL;
    let h = TITLE + strips * (width as u32 * CELL + COLUMN_AXIS + GAP) + LEGEND + MARGIN;
    (w, h)
}

/// The pixel at the centre of cell `(row, col)`.
pub fn cell_centre(width: usize, row: usize, col: usize) -> (u32, u32) {
    let strip = (col / STRIP) as u32;
    let x = MARGIN + ROW_AXIS + (col % STRIP) as u32 * CELL + CELL / 2;
    let y = TITLE + strip * (width as u32 * CELL + COLUMN_AXIS + GAP) + row as u32 * CELL + CELL / 2;
    (x, y)
}

/// The base colour of a cell: an obstacle, the first colour there (the
/// pursued one on top, the others paler), or the background.
fn base(tunnel: &Tunnel, r: usize, c: usize) -> RGBColor {
    if tunnel.is_obstacle(r, c) {
        return OBSTACLE;
    }
    (0..tunnel.params.colors)
        .find(|&k| tunnel.is_color(k, r, c))
        .map(|k| {
            let col = COLORS[k.min(COLORS.len() - 1)];
            if k == PURSUED {
                col
            } else {
                mix(col, BACKGROUND, 0.25)
            }
        })
        .unwrap_or(BACKGROUND)
}

/// What the title says about the run.
pub struct Caption {
    /// The legibility weight.
    pub alpha: f64,
    /// Trials drawn.
    pub trials: usize,
    /// Seed of the tunnel.
    pub seed: u64,
    /// The observer model.
    pub observer: ObserverModel,
    /// How actions were picked (`argmax`, `sampled (tau 0.5)`).
    pub actions: String,
}

/// Draw `tunnel` and the visit frequency `visits[row * L + col]` (in `[0, 1]`).
pub fn draw(tunnel: &Tunnel, visits: &[f64], caption: &Caption) -> Result<Image> {
    let p = &tunnel.params;
    let (w, h) = size(p.length, p.width);
    Image::draw(w, h, |root| {
        root.fill(&WHITE)?;
        let observer = match caption.observer {
            ObserverModel::Boltzmann { tau } => format!("Boltzmann observer τ = {tau}"),
            ObserverModel::EpsilonGreedy { eps } => format!("ε-greedy observer ε = {eps}"),
            ObserverModel::Greedy => "greedy observer".to_string(),
        };
        let lines = [
            format!(
                "Tunnel trajectories at α = {}: {} trials on one tunnel (seed {})",
                caption.alpha, caption.trials, caption.seed
            ),
            format!(
                "{} x {} cells, {} colours, pursuing C0 (red); {observer}, {} actions",
                p.length, p.width, p.colors, caption.actions
            ),
        ];
        let mid = (w / 2) as i32;
        root.draw(&Text::new(
            lines[0].clone(),
            (mid, 20),
            centred(text(20.0, BLACK)),
        ))?;
        root.draw(&Text::new(
            lines[1].clone(),
            (mid, 46),
            centred(text(15.0, BLACK)),
        ))?;
        for (k, first) in (0..p.length).step_by(STRIP).enumerate() {
            let cols = STRIP.min(p.length - first);
            let top = TITLE + k as u32 * (p.width as u32 * CELL + COLUMN_AXIS + GAP);
            let area = root.clone().shrink(
                (MARGIN, top),
                (ROW_AXIS + cols as u32 * CELL, p.width as u32 * CELL + COLUMN_AXIS),
            );
            draw_strip(&area, tunnel, visits, first, cols)?;
        }
        let strips = p.length.div_ceil(STRIP) as u32;
        let top = TITLE + strips * (p.width as u32 * CELL + COLUMN_AXIS + GAP);
        draw_legend(root, top, p.colors)
    })
}

/// Columns `first..first + cols`, row 0 at the top (plot `y = -row`).
fn draw_strip(area: &Area, tunnel: &Tunnel, visits: &[f64], first: usize, cols: usize) -> DrawResult {
    let (l, rows) = (tunnel.params.length, tunnel.params.width);
    let x0 = first as f64 - 0.5;
    let mut chart = ChartBuilder::on(area)
        .x_label_area_size(COLUMN_AXIS)
        .y_label_area_size(ROW_AXIS)
        .build_cartesian_2d(x0..x0 + cols as f64, -(rows as f64) + 0.5..0.5)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(cols / 10 + 1)
        .y_labels(rows / 2 + 1)
        .x_label_formatter(&|x| format!("{}", x.round() as i64))
        .y_label_formatter(&|y| format!("{}", -y.round() as i64))
        .x_desc("column")
        .y_desc("row")
        .label_style(text(12.0, BLACK))
        .axis_desc_style(text(13.0, BLACK))
        .draw()?;
    let cell = |c: usize, r: usize, inset: f64| {
        let (x, y) = (c as f64, -(r as f64));
        [
            (x - 0.5 + inset, y + 0.5 - inset),
            (x + 0.5 - inset, y - 0.5 + inset),
        ]
    };
    let mut shapes = Vec::with_capacity(2 * rows * cols);
    for r in 0..rows {
        for c in first..first + cols {
            let b = base(tunnel, r, c);
            shapes.push(Rectangle::new(cell(c, r, 0.0), b.filled()));
            let f = visits[r * l + c];
            if f > 0.0 {
                let trail = mix(b, TRAIL, 0.35 + 0.65 * f);
                shapes.push(Rectangle::new(cell(c, r, 1.0 / CELL as f64), trail.filled()));
            }
        }
    }
    chart.draw_series(shapes)?;
    Ok(())
}

/// The colours' swatches, then the trail's scale from 0 to 1.
fn draw_legend(root: &Area, top: u32, colors: usize) -> DrawResult {
    let y = (top + LEGEND / 2) as i32;
    let label = |s: String, x: i32| Text::new(s, (x, y), left(text(14.0, BLACK)));
    let swatch = |x: i32, c: RGBColor| Rectangle::new([(x, y - 7), (x + 14, y + 7)], c.filled());
    let mut x = (MARGIN + ROW_AXIS) as i32;
    for k in 0..colors.min(COLORS.len()) {
        let name = if k == PURSUED {
            format!("C0 pursued ({})", NAMES[k])
        } else {
            format!("C{k} ({})", NAMES[k])
        };
        let c = if k == PURSUED {
            COLORS[k]
        } else {
            mix(COLORS[k], BACKGROUND, 0.25)
        };
        root.draw(&swatch(x, c))?;
        root.draw(&label(name, x + 20))?;
        x += if k == PURSUED { 150 } else { 105 };
    }
    root.draw(&swatch(x, OBSTACLE))?;
    root.draw(&label("obstacle".to_string(), x + 20))?;
    x += 110;
    root.draw(&label("share of trials through a cell:".to_string(), x))?;
    x += 215;
    root.draw(&label("0".to_string(), x))?;
    x += 14;
    for i in 0..=20 {
        let f = i as f64 / 20.0;
        let c = mix(BACKGROUND, TRAIL, 0.35 + 0.65 * f);
        root.draw(&Rectangle::new(
            [(x + 6 * i, y - 7), (x + 6 * i + 6, y + 7)],
            c.filled(),
        ))?;
    }
    root.draw(&label("1".to_string(), x + 6 * 21 + 6))?;
    Ok(())
}

/// Visit frequencies of `paths` (rows per column) on an `L`-column tunnel.
pub(crate) fn visit_frequency(tunnel: &Tunnel, paths: &[Vec<usize>]) -> Vec<f64> {
    let l = tunnel.params.length;
    let mut v = vec![0.0; tunnel.params.width * l];
    for path in paths {
        for (c, &r) in path.iter().enumerate() {
            v[r * l + c] += 1.0;
        }
    }
    let n = paths.len().max(1) as f64;
    v.iter_mut().for_each(|x| *x /= n);
    v
}

/// One tunnel drawn from `seed`, `trials` episodes on it per alpha (start
/// rows drawn among the passable ones), written as `dir/tunnel_alpha{alpha}.png`.
pub fn figures(
    set: &PolicySet,
    cfg: &EvalConfig,
    alphas: &[f64],
    trials: usize,
    seed: u64,
    dir: &Path,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(dir).map_err(|source| Error::io(dir, source))?;
    let mut rng = StdRng::seed_from_u64(seed);
    let tunnel = Tunnel::generate(&cfg.params, &mut rng);
    let starts: Vec<usize> = (0..trials)
        .map(|_| tunnel.start_rows[rng.random_range(0..tunnel.start_rows.len())])
        .collect();
    let eps: Vec<(&Tunnel, usize)> = starts.iter().map(|&r| (&tunnel, r)).collect();
    let observer = observer(set, cfg)?;
    let mut out = Vec::new();
    for &alpha in alphas {
        let head = head_for(set, cfg.observer, alpha)?;
        let mut srng = StdRng::seed_from_u64(seed ^ 0xf1_9000);
        let sample = cfg.sample.map(|tau| (tau, &mut srng));
        let r = rollout(set, &head, &eps, sample, None)?;
        let caption = Caption {
            alpha,
            trials,
            seed,
            observer,
            actions: actions(cfg.sample).to_string(),
        };
        let img = draw(&tunnel, &visit_frequency(&tunnel, &r.paths), &caption)?;
        let path = dir.join(format!("tunnel_alpha{alpha}.png"));
        img.write_png(&path)?;
        out.push(path);
    }
    Ok(out)
}
