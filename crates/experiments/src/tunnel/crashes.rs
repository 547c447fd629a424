//! Why episodes hit obstacles (`legible eval tunnel --crashes`): a trained
//! agent's failures split into two kinds that call for different fixes.
//!
//! - *Blind*: from the cell before the obstacle another move still led to
//!   the end, so the network did not see (or did not value) the obstacle
//!   beside it. More examples of entering obstacles help.
//! - *Dead end*: some steps earlier the agent entered a cell from which
//!   every path hits an obstacle (between a wall and a line, say), a failure
//!   to look ahead.
//!
//! Each crash is also counted by the shape it hit (the first placed shape
//! that covers the cell).

use serde::Serialize;

use super::env::{Agent, Tunnel};

/// Crashes of one rollout, by kind and by the shape hit.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Crashes {
    /// Episodes that ended in an obstacle: `blind + dead_end`.
    pub crashes: usize,
    /// Crashes where another move from the cell before was still safe.
    pub blind: usize,
    /// Crashes after entering a cell from which every path hits an obstacle.
    pub dead_end: usize,
    /// Mean steps from entering the dead end to the crash (0 with none).
    pub dead_end_steps: f64,
    /// Crashes into a 2 x 2 or 3 x 3 square.
    pub square: usize,
    /// Crashes into a vertical line.
    pub vertical: usize,
    /// Crashes into a horizontal line.
    pub horizontal: usize,
}

impl Crashes {
    /// The counts as `(row name, cell)`, in table order.
    pub(crate) fn rows(&self) -> [(&'static str, String); 7] {
        [
            ("crashes", self.crashes.to_string()),
            ("blind", self.blind.to_string()),
            ("dead end", self.dead_end.to_string()),
            ("steps in the dead end", format!("{:.1}", self.dead_end_steps)),
            ("hit a square", self.square.to_string()),
            ("hit a vertical line", self.vertical.to_string()),
            ("hit a horizontal line", self.horizontal.to_string()),
        ]
    }
}

/// Classify the crashes of finished `agents`, each with the rows it
/// visited column by column (`paths`, as `eval::rollout` records them).
pub(crate) fn classify<'a>(
    episodes: impl IntoIterator<Item = (&'a Tunnel, &'a Agent, &'a [usize])>,
) -> Crashes {
    let mut out = Crashes::default();
    let mut steps = 0usize;
    for (t, agent, path) in episodes {
        if !agent.crashed {
            continue;
        }
        out.crashes += 1;
        let ok = t.passable();
        let at = path.len() - 1;
        // The first visited cell with no way through: the obstacle itself
        // for a blind crash.
        let doomed = (0..=at)
            .find(|&c| !ok[t.cell(path[c], c)])
            .expect("a crashed path ends on an obstacle");
        if doomed == at {
            out.blind += 1;
        } else {
            out.dead_end += 1;
            steps += at - doomed;
        }
        match t.obstacle_shapes.iter().find(|s| s.contains(path[at], at)) {
            Some(s) if s.height > 1 && s.len > 1 => out.square += 1,
            Some(s) if s.len == 1 => out.vertical += 1,
            Some(_) => out.horizontal += 1,
            None => {}
        }
    }
    if out.dead_end > 0 {
        out.dead_end_steps = steps as f64 / out.dead_end as f64;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tunnel::env::{Rect, TunnelParams, DOWN, STAY, UP};

    /// 3 rows x 8 columns; a 2-cell vertical line at column 6, rows 1-2, and
    /// a 2x2 square at rows 0-1, columns 3-4.
    fn tunnel() -> Tunnel {
        let params = TunnelParams {
            length: 8,
            width: 3,
            sight: 4,
            colors: 1,
            ..TunnelParams::default()
        };
        let l = params.length;
        let shapes = [
            Rect {
                row: 1,
                col: 6,
                height: 2,
                len: 1,
            },
            Rect {
                row: 0,
                col: 3,
                height: 2,
                len: 2,
            },
        ];
        let mut obstacle = vec![false; params.width * l];
        for s in &shapes {
            for r in s.row..s.row + s.height {
                for c in s.col..s.col + s.len {
                    obstacle[r * l + c] = true;
                }
            }
        }
        let color = vec![vec![false; params.width * l]];
        let mut t = Tunnel::from_cells(params, obstacle, color);
        t.obstacle_shapes = shapes.to_vec();
        t
    }

    fn run(t: &Tunnel, row: usize, actions: &[usize]) -> (Agent, Vec<usize>) {
        let mut a = Agent::new(t, row, 0);
        let mut path = vec![row];
        for &act in actions {
            a.step(t, act);
            path.push(a.row);
            if a.done {
                break;
            }
        }
        (a, path)
    }

    #[test]
    fn passable_cells_lead_around_the_obstacles() {
        let t = tunnel();
        let ok = t.passable();
        // Column 5: only row 0 reaches row 0 of column 6, the one open cell.
        assert_eq!([0, 1, 2].map(|r| ok[t.cell(r, 5)]), [true, true, false]);
        assert!(!ok[t.cell(1, 6)] && ok[t.cell(0, 6)]);
        // Column 2: rows 1 and 2 pass under the square, row 0 cannot.
        assert_eq!([0, 1, 2].map(|r| ok[t.cell(r, 2)]), [false, true, true]);
    }

    #[test]
    fn crashes_are_blind_or_dead_ends_and_counted_by_shape() {
        let t = tunnel();
        // Row 1 straight into the square at column 3: blind (down was open).
        let blind = run(&t, 1, &[STAY, STAY, STAY]);
        // Down to row 2 under the square, stay: column 5 row 2 is a dead end
        // (the line blocks rows 1-2 at column 6), the crash one step later.
        let dead = run(&t, 1, &[DOWN, STAY, STAY, STAY, STAY, STAY]);
        // Under the square, then up to row 0 before the line: success.
        let ok = run(&t, 2, &[STAY, STAY, STAY, STAY, UP, UP, STAY]);
        assert!(blind.0.crashed && dead.0.crashed && ok.0.success());
        let c = classify([&blind, &dead, &ok].map(|(a, p)| (&t, a, p.as_slice())));
        assert_eq!(
            c,
            Crashes {
                crashes: 2,
                blind: 1,
                dead_end: 1,
                dead_end_steps: 1.0,
                square: 1,
                vertical: 1,
                horizontal: 0,
            }
        );
    }
}
