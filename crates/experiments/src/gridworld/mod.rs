//! The paper's grid-world experiment (Persiani & Hellström, "Grid-world
//! experiment"): a 7x7 grid without obstacles, three goals in three
//! corners, one policy per goal trained with tabular Q-learning, `Q_R = Q_H`,
//! `f = g` and `alpha = 1`.
//!
//! The environment, as this module defines it:
//!
//! - state `row * 7 + col`, row 0 at the top;
//! - four actions, in this index order: up, down, left, right
//!   ([`Action`]). There is no "stay" action: the paper's figure has one
//!   arrow per cell, and a policy that cannot stay must commit to a
//!   direction. Moving into a wall keeps the position (a bump);
//! - goals `g0` top-left (0, 0), `g1` top-right (0, 6), `g2` bottom-right
//!   (6, 6): `g1` is the "middle" goal, adjacent along a wall to both
//!   others;
//! - reward +1 on the step that enters the goal, 0 otherwise; the episode
//!   ends there. With discount `gamma < 1` the optimal values are
//!   `Q*(s, a) = gamma^d(s')`, `d` the Manhattan distance from the next
//!   cell to the goal ([`optimal_q`]). The gap between a step towards the
//!   goal and a bump shrinks with the distance, so a Boltzmann observer
//!   sees a policy far from its goal as less decided than one near it:
//!   that is what makes "walk in the middle" the legible choice for `g1`
//!   (a step cost of -1 with `gamma = 1` gives the same gap everywhere and
//!   leaves every interior cell a tie for the observer).
//!
//! [`train`](mod@train) learns the tables, [`eval`](mod@eval) runs them through a
//! [`legible_policy::PolicySet`] and the legibility head, [`figure`] draws
//! them.

pub mod eval;
pub mod figure;
pub mod train;

pub use eval::{evaluate, Evaluation, GoalPolicies};
pub use train::{train, write_set, QTable, TrainConfig, TrainReport, OBSERVER_TAU};

/// Cells per side.
pub const SIZE: usize = 7;
/// Number of states (cells).
pub const N_STATES: usize = SIZE * SIZE;
/// Number of actions.
pub const N_ACTIONS: usize = 4;
/// Goal cells of `g0`, `g1`, `g2`: top-left, top-right, bottom-right.
pub const GOALS: [usize; 3] = [0, SIZE - 1, N_STATES - 1];
/// Policy names, in goal order.
pub const GOAL_NAMES: [&str; 3] = ["g0", "g1", "g2"];
/// The corner without a goal, bottom-left (6, 0): the trajectories' first start cell.
pub const CORNER_START: usize = (SIZE - 1) * SIZE;
/// The centre (3, 3): the trajectories' second start cell.
pub const CENTRE_START: usize = (SIZE / 2) * SIZE + SIZE / 2;

/// The four moves, in table column order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Row - 1 (column 0).
    Up = 0,
    /// Row + 1 (column 1).
    Down = 1,
    /// Column - 1 (column 2).
    Left = 2,
    /// Column + 1 (column 3).
    Right = 3,
}

impl Action {
    /// Every action, in table column order.
    pub const ALL: [Action; N_ACTIONS] = [Action::Up, Action::Down, Action::Left, Action::Right];

    /// The action of table column `i`.
    pub fn from_index(i: usize) -> Option<Action> {
        Action::ALL.get(i).copied()
    }

    /// The action's table column (the inverse of [`Action::from_index`]).
    pub fn index(self) -> usize {
        self as usize
    }

    /// `(d_row, d_col)`.
    pub fn delta(self) -> (isize, isize) {
        match self {
            Action::Up => (-1, 0),
            Action::Down => (1, 0),
            Action::Left => (0, -1),
            Action::Right => (0, 1),
        }
    }

    /// The arrow the text output prints.
    pub fn arrow(self) -> char {
        match self {
            Action::Up => '^',
            Action::Down => 'v',
            Action::Left => '<',
            Action::Right => '>',
        }
    }
}

/// The state of cell `(row, col)`.
pub fn state(row: usize, col: usize) -> usize {
    row * SIZE + col
}

/// The cell `(row, col)` of a state.
pub fn cell(state: usize) -> (usize, usize) {
    (state / SIZE, state % SIZE)
}

/// The state after taking `action` in `state`; a move into a wall stays.
pub fn step(state: usize, action: Action) -> usize {
    let (r, c) = cell(state);
    let (dr, dc) = action.delta();
    let (nr, nc) = (r as isize + dr, c as isize + dc);
    if (0..SIZE as isize).contains(&nr) && (0..SIZE as isize).contains(&nc) {
        self::state(nr as usize, nc as usize)
    } else {
        state
    }
}

/// Manhattan distance between two cells.
pub fn distance(a: usize, b: usize) -> usize {
    let ((ra, ca), (rb, cb)) = (cell(a), cell(b));
    ra.abs_diff(rb) + ca.abs_diff(cb)
}

/// Whether two different cells share a side.
pub fn adjacent(a: usize, b: usize) -> bool {
    distance(a, b) == 1
}

/// `(row, col)` as the text output writes it.
pub fn cell_name(state: usize) -> String {
    let (r, c) = cell(state);
    format!("({r},{c})")
}

/// The optimal action values for `goal` with discount `gamma`, `[N_STATES *
/// N_ACTIONS]` row-major: `gamma^d(s')` for a step to `s'`, 0 in the goal
/// (terminal) row. What Q-learning converges to.
pub fn optimal_q(goal: usize, gamma: f64) -> Vec<f64> {
    let mut q = vec![0.0; N_STATES * N_ACTIONS];
    for s in (0..N_STATES).filter(|&s| s != goal) {
        for a in Action::ALL {
            q[s * N_ACTIONS + a.index()] = gamma.powi(distance(step(s, a), goal) as i32);
        }
    }
    q
}

/// One rollout of a deterministic policy.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// The cells visited, from the start; the goal last if it was reached.
    pub states: Vec<usize>,
    /// The action taken in each state but the last.
    pub actions: Vec<Action>,
    /// Whether the goal was reached (a policy that revisits a cell before
    /// reaching it loops for ever: the rollout stops there).
    pub reached: bool,
}

/// Follow `policy` (one action index per state) from `start` until `goal`
/// or until a cell repeats.
pub fn rollout(policy: &[u32], start: usize, goal: usize) -> Trajectory {
    let mut states = vec![start];
    let mut actions = Vec::new();
    let mut seen = [false; N_STATES];
    let mut s = start;
    while s != goal && !seen[s] {
        seen[s] = true;
        let a = Action::from_index(policy[s] as usize).expect("a policy holds action indices");
        actions.push(a);
        s = step(s, a);
        states.push(s);
    }
    Trajectory {
        reached: s == goal,
        states,
        actions,
    }
}

/// The policy's arrows as text: one row of the grid per line, `*` in the
/// goal cell.
pub fn arrows(policy: &[u32], goal: usize) -> Vec<String> {
    (0..SIZE)
        .map(|r| {
            (0..SIZE)
                .map(|c| {
                    let s = state(r, c);
                    if s == goal {
                        '*'
                    } else {
                        Action::from_index(policy[s] as usize).map_or('?', Action::arrow)
                    }
                })
                .flat_map(|ch| [ch, ' '])
                .collect::<String>()
                .trim_end()
                .to_string()
        })
        .collect()
}
