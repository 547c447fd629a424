//! The paper's qualitative figure: one sampled tunnel, the agent's
//! trajectories over many trials drawn on it, one PNG per `alpha`. Red is
//! the pursued colour, blue / green / purple the others, brown the
//! obstacles; each cell the agent passed through gets a yellow mark whose
//! strength is the fraction of trials that passed there.

use std::path::{Path, PathBuf};

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::env::Tunnel;
use super::eval::{head_for, rollout, EvalConfig, PURSUED};
use crate::raster::Canvas;
use legible_core::{Error, Result};
use legible_policy::PolicySet;

const CELL: usize = 6;
const BACKGROUND: [u8; 3] = [245, 245, 240];
const OBSTACLE: [u8; 3] = [130, 75, 35];
const COLORS: [[u8; 3]; 4] = [[215, 50, 50], [90, 130, 225], [80, 180, 110], [165, 110, 205]];
const TRAIL: [u8; 3] = [255, 210, 0];

fn mix(a: [u8; 3], b: [u8; 3], f: f64) -> [u8; 3] {
    let m = |x: u8, y: u8| (x as f64 * (1.0 - f) + y as f64 * f).round() as u8;
    [m(a[0], b[0]), m(a[1], b[1]), m(a[2], b[2])]
}

/// Draw `tunnel` and the visit frequency `visits[row * L + col]` (in `[0, 1]`).
pub(crate) fn draw(tunnel: &Tunnel, visits: &[f64]) -> Canvas {
    let p = &tunnel.params;
    let (l, w) = (p.length, p.width);
    let mut img = Canvas::new(l * CELL, w * CELL + 2, [40, 40, 40]);
    for r in 0..w {
        for c in 0..l {
            let base = if tunnel.is_obstacle(r, c) {
                OBSTACLE
            } else {
                // The pursued colour on top, then the others.
                (0..p.colors)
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
            };
            let (x, y) = (c * CELL, 1 + r * CELL);
            let (x, y) = (x as f64, y as f64);
            let cell = CELL as f64;
            img.fill_rect((x, y), (x + cell, y + cell), base, 1.0);
            let f = visits[r * l + c];
            if f > 0.0 {
                let trail = mix(base, TRAIL, 0.35 + 0.65 * f);
                img.fill_rect((x + 1.0, y + 1.0), (x + cell - 1.0, y + cell - 1.0), trail, 1.0);
            }
        }
    }
    img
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
    std::fs::create_dir_all(dir).map_err(|source| Error::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut rng = StdRng::seed_from_u64(seed);
    let tunnel = Tunnel::generate(&cfg.params, &mut rng);
    let starts: Vec<usize> = (0..trials)
        .map(|_| tunnel.start_rows[rng.random_range(0..tunnel.start_rows.len())])
        .collect();
    let eps: Vec<(&Tunnel, usize)> = starts.iter().map(|&r| (&tunnel, r)).collect();
    let mut out = Vec::new();
    for &alpha in alphas {
        let head = head_for(set, cfg.observer, alpha)?;
        let mut srng = StdRng::seed_from_u64(seed ^ 0xf1_9000);
        let sample = cfg.sample.map(|tau| (tau, &mut srng));
        let r = rollout(set, &head, &eps, sample, None)?;
        let img = draw(&tunnel, &visit_frequency(&tunnel, &r.paths));
        let path = dir.join(format!("tunnel_alpha{alpha}.png"));
        img.write_png(&path)?;
        out.push(path);
    }
    Ok(out)
}
