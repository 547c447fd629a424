//! The tunnel environment of the paper's DQN experiment: a tunnel of
//! `length` columns and `width` rows with obstacle cells and `colors`
//! layers of coloured cells (a `C`-colour tunnel is `C` single-colour
//! tunnels sharing obstacles and the agent). The agent starts in column 0
//! and advances one column per step; its action moves it one row up
//! (`row - 1`), down (`row + 1`, both clamped at the walls) or keeps the
//! row. Entering a cell of the pursued colour gives `+1`, an obstacle
//! `-10` and ends the episode; reaching the last column ends it with
//! success.
//!
//! Generation: per colour `rects` rectangles (2-5 rows by 4-16 columns),
//! then `obstacles` obstacles, each a square (2 x 2 or 3 x 3) or a line
//! (vertical 3-6 cells or horizontal 3-8 cells), none in the first three
//! columns; coloured cells under an obstacle are cleared. A tunnel with no
//! obstacle-free path from column 0 to the end is drawn again, and the
//! start row is drawn among the rows such a path starts from.

use rand::Rng;
use serde::Serialize;

/// Action index 0 (the network's first Q-value): one row up, `row - 1`,
/// clamped at row 0.
pub const UP: usize = 0;
/// Action index 1: one row down, `row + 1`, clamped at the last row.
pub const DOWN: usize = 1;
/// Action index 2: keep the row.
pub const STAY: usize = 2;
/// Number of actions (the network's Q-values per policy).
pub const ACTIONS: usize = 3;

/// The environment's parameters. Defaults are the paper's text; the
/// authors' published code differs (see the README's Tunnel section):
/// length 170 and a 0.1 cost per up/down move.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TunnelParams {
    /// Columns `L`; an episode is `L - 1` steps unless it crashes.
    pub length: usize,
    /// Rows `W`.
    pub width: usize,
    /// Columns `S` the agent sees, its own included (the state's last axis).
    pub sight: usize,
    /// Colour layers `C`; the state has `2 + C` channels.
    pub colors: usize,
    /// Coloured rectangles per colour.
    pub rects: usize,
    /// Obstacle shapes placed (shared by every colour).
    pub obstacles: usize,
    /// Reward for entering a cell of the pursued colour.
    pub color_reward: f64,
    /// Reward for entering an obstacle (ends the episode).
    pub obstacle_reward: f64,
    /// Cost subtracted for every up or down move (0 in the paper's text).
    pub steer_cost: f64,
}

impl Default for TunnelParams {
    fn default() -> Self {
        TunnelParams {
            length: 200,
            width: 12,
            sight: 20,
            colors: 1,
            rects: 5,
            obstacles: 10,
            color_reward: 1.0,
            obstacle_reward: -10.0,
            steer_cost: 0.0,
        }
    }
}

/// One generated tunnel. Cells are row-major: `cell(row, col) = row * length + col`.
#[derive(Debug, Clone)]
pub struct Tunnel {
    /// The parameters it was made with.
    pub params: TunnelParams,
    /// `width * length` cells, true where an obstacle is.
    pub obstacle: Vec<bool>,
    /// One layer per colour.
    pub color: Vec<Vec<bool>>,
    /// Rows from which an obstacle-free path reaches the end.
    pub start_rows: Vec<usize>,
    /// The rectangles placed, per colour.
    pub rects: Vec<Vec<Rect>>,
    /// The obstacle shapes placed (squares and lines).
    pub obstacle_shapes: Vec<Rect>,
}

/// Cells `row..row + height` by `col..col + len`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    /// The top row.
    pub row: usize,
    /// The first column.
    pub col: usize,
    /// Rows covered.
    pub height: usize,
    /// Columns covered.
    pub len: usize,
}

impl Rect {
    /// Whether cell `(row, col)` is inside.
    pub fn contains(&self, row: usize, col: usize) -> bool {
        (self.row..self.row + self.height).contains(&row) && (self.col..self.col + self.len).contains(&col)
    }
}

impl Tunnel {
    /// The index of cell `(row, col)` in the row-major layers,
    /// `row * length + col` (unchecked).
    pub fn cell(&self, row: usize, col: usize) -> usize {
        row * self.params.length + col
    }

    /// Whether `(row, col)` is an obstacle; panics outside the tunnel.
    pub fn is_obstacle(&self, row: usize, col: usize) -> bool {
        self.obstacle[self.cell(row, col)]
    }

    /// Whether `(row, col)` has colour `c`; panics outside the tunnel or
    /// for `c >= colors`.
    pub fn is_color(&self, c: usize, row: usize, col: usize) -> bool {
        self.color[c][self.cell(row, col)]
    }

    /// A tunnel of these cells (`obstacle` and each colour layer row-major,
    /// `width * length`), with its start rows found; no rectangles or
    /// shapes are recorded. Hand-made tunnels (tests, custom layouts) start
    /// here; `rects` and `obstacle_shapes` may be filled in afterwards.
    pub fn from_cells(params: TunnelParams, obstacle: Vec<bool>, color: Vec<Vec<bool>>) -> Tunnel {
        let cells = params.width * params.length;
        assert!(
            obstacle.len() == cells && color.len() == params.colors && color.iter().all(|c| c.len() == cells),
            "tunnel layers must be {} colours of {cells} cells",
            params.colors
        );
        let mut t = Tunnel {
            rects: vec![Vec::new(); params.colors],
            params,
            obstacle,
            color,
            start_rows: Vec::new(),
            obstacle_shapes: Vec::new(),
        };
        let ok = t.passable();
        t.start_rows = (0..t.params.width).filter(|&r| ok[t.cell(r, 0)]).collect();
        t
    }

    /// `ok[row * length + col]`: from `(row, col)` an obstacle-free path
    /// reaches the last column (one backward pass over the columns).
    pub fn passable(&self) -> Vec<bool> {
        let (l, w) = (self.params.length, self.params.width);
        let mut ok = vec![false; w * l];
        for r in 0..w {
            ok[self.cell(r, l - 1)] = !self.is_obstacle(r, l - 1);
        }
        for col in (0..l.saturating_sub(1)).rev() {
            for r in 0..w {
                let next = r.saturating_sub(1)..=(r + 1).min(w - 1);
                ok[self.cell(r, col)] =
                    !self.is_obstacle(r, col) && next.into_iter().any(|q| ok[self.cell(q, col + 1)]);
            }
        }
        ok
    }

    /// Draw a tunnel (again until one is passable).
    pub fn generate<R: Rng + ?Sized>(params: &TunnelParams, rng: &mut R) -> Tunnel {
        loop {
            let t = Self::draw(params, rng);
            if !t.start_rows.is_empty() {
                return t;
            }
        }
    }

    fn draw<R: Rng + ?Sized>(p: &TunnelParams, rng: &mut R) -> Tunnel {
        let (l, w) = (p.length, p.width);
        let first = 3.min(l.saturating_sub(1));
        let mut color = vec![vec![false; w * l]; p.colors];
        let mut rects = vec![Vec::with_capacity(p.rects); p.colors];
        for (layer, placed) in color.iter_mut().zip(rects.iter_mut()) {
            for _ in 0..p.rects {
                let h = rng.random_range(2..=5usize).min(w);
                let len = rng.random_range(4..=16usize).min(l - first);
                let r0 = rng.random_range(0..=w - h);
                let c0 = rng.random_range(first..=l - len);
                placed.push(fill(layer, l, r0, c0, h, len));
            }
        }
        let mut obstacle = vec![false; w * l];
        let mut obstacle_shapes = Vec::with_capacity(p.obstacles);
        for _ in 0..p.obstacles {
            let (h, len) = match rng.random_range(0..4u32) {
                0 | 1 => {
                    let s = rng.random_range(2..=3usize);
                    (s, s)
                }
                2 => (rng.random_range(3..=6usize), 1),
                _ => (1, rng.random_range(3..=8usize)),
            };
            let (h, len) = (h.min(w), len.min(l - first));
            let r0 = rng.random_range(0..=w - h);
            let c0 = rng.random_range(first..=l - len);
            obstacle_shapes.push(fill(&mut obstacle, l, r0, c0, h, len));
        }
        for layer in color.iter_mut() {
            for (c, &o) in layer.iter_mut().zip(&obstacle) {
                *c &= !o;
            }
        }
        let mut t = Tunnel::from_cells(p.clone(), obstacle, color);
        t.rects = rects;
        t.obstacle_shapes = obstacle_shapes;
        t
    }

    /// Along obstacle-free paths from `(start_row, 0)` to the last column:
    /// the most cells of colour `c` one can enter (`c = None`: 0), or
    /// `None` when no such path exists.
    pub fn best_from(&self, start_row: usize, c: Option<usize>) -> Option<u32> {
        let (l, w) = (self.params.length, self.params.width);
        if self.is_obstacle(start_row, 0) {
            return None;
        }
        let mut best: Vec<Option<u32>> = (0..w).map(|r| (r == start_row).then_some(0)).collect();
        for col in 1..l {
            let next: Vec<Option<u32>> = (0..w)
                .map(|r| {
                    if self.is_obstacle(r, col) {
                        return None;
                    }
                    let from = r.saturating_sub(1)..=(r + 1).min(w - 1);
                    let prev = from.filter_map(|q| best[q]).max()?;
                    Some(prev + c.map_or(0, |c| self.is_color(c, r, col) as u32))
                })
                .collect();
            best = next;
        }
        best.into_iter().flatten().max()
    }
}

fn fill(layer: &mut [bool], l: usize, r0: usize, c0: usize, h: usize, len: usize) -> Rect {
    for r in r0..r0 + h {
        layer[r * l + c0..r * l + c0 + len].fill(true);
    }
    Rect {
        row: r0,
        col: c0,
        height: h,
        len,
    }
}

/// What one step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Reward for the pursued colour (with the steering cost).
    pub reward: f64,
    /// The episode ended on this step (an obstacle, or the last column).
    pub done: bool,
}

/// An agent in a tunnel, pursuing one colour.
#[derive(Debug, Clone)]
pub struct Agent {
    /// The current row, 0 at the top.
    pub row: usize,
    /// The current column; starts at 0, one more per step.
    pub col: usize,
    /// The colour whose cells are rewarded.
    pub pursued: usize,
    /// The episode is over: no more [`Agent::step`]s.
    pub done: bool,
    /// The episode ended in an obstacle.
    pub crashed: bool,
    /// Cells of each colour entered so far.
    pub gathered: Vec<u32>,
    /// The return so far (pursued colour, obstacle, steering costs).
    pub reward: f64,
}

impl Agent {
    /// An agent at `(row, 0)` pursuing colour `pursued`, nothing gathered;
    /// already `done` in a tunnel of one column.
    pub fn new(tunnel: &Tunnel, row: usize, pursued: usize) -> Agent {
        Agent {
            row,
            col: 0,
            pursued,
            done: tunnel.params.length <= 1,
            crashed: false,
            gathered: vec![0; tunnel.params.colors],
            reward: 0.0,
        }
    }

    /// Success: reached the end without an obstacle.
    pub fn success(&self) -> bool {
        self.done && !self.crashed
    }

    /// Takes `action` ([`UP`], [`DOWN`] or [`STAY`]) and advances one
    /// column. Panics on another action or when the episode is already
    /// [`done`](Agent::done).
    pub fn step(&mut self, tunnel: &Tunnel, action: usize) -> Step {
        assert!(!self.done, "step after the episode ended");
        let p = &tunnel.params;
        let mut reward = 0.0;
        match action {
            UP => {
                self.row = self.row.saturating_sub(1);
                reward -= p.steer_cost;
            }
            DOWN => {
                self.row = (self.row + 1).min(p.width - 1);
                reward -= p.steer_cost;
            }
            STAY => {}
            _ => panic!("action {action} is not one of up (0), down (1), stay (2)"),
        }
        self.col += 1;
        if tunnel.is_obstacle(self.row, self.col) {
            reward += p.obstacle_reward;
            self.crashed = true;
            self.done = true;
        } else {
            for (c, g) in self.gathered.iter_mut().enumerate() {
                if tunnel.is_color(c, self.row, self.col) {
                    *g += 1;
                    if c == self.pursued {
                        reward += p.color_reward;
                    }
                }
            }
            self.done = self.col + 1 >= p.length;
        }
        self.reward += reward;
        Step {
            reward,
            done: self.done,
        }
    }

    /// The state `[2 + C, W, S]` (obstacles, agent, colour 0..C-1) of the
    /// next `S` columns from the agent's (window column 0 is the agent's
    /// column; columns past the end are empty), written into `out`.
    pub fn observe_into(&self, tunnel: &Tunnel, out: &mut [i64]) {
        let p = &tunnel.params;
        let (w, s) = (p.width, p.sight);
        let plane = w * s;
        assert_eq!(out.len(), (2 + p.colors) * plane, "observation buffer size");
        out.fill(0);
        for r in 0..w {
            for j in 0..s {
                let col = self.col + j;
                if col >= p.length {
                    break;
                }
                let i = r * s + j;
                let cell = tunnel.cell(r, col);
                out[i] = tunnel.obstacle[cell] as i64;
                for c in 0..p.colors {
                    out[(2 + c) * plane + i] = tunnel.color[c][cell] as i64;
                }
            }
        }
        out[plane + self.row * s] = 1;
    }

    /// [`Agent::observe_into`] into a new vector of `(2 + C) * W * S`
    /// values.
    pub fn observe(&self, tunnel: &Tunnel) -> Vec<i64> {
        let p = &tunnel.params;
        let mut v = vec![0; (2 + p.colors) * p.width * p.sight];
        self.observe_into(tunnel, &mut v);
        v
    }
}

/// Policy `c`'s view of a `[2 + C, W, S]` state: the paper's `M0` (colour
/// `c`), `M1` (obstacles), `M2` (agent), i.e. channels `[2 + c, 0, 1]`.
pub fn view_channels(c: usize) -> [usize; 3] {
    [2 + c, 0, 1]
}
