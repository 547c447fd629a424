//! The paper's grid-world experiment end to end: Q-learning, the shipped
//! policy set, the legible policies through `PolicySet` and the legibility
//! head, the paper's two qualitative claims, `L` along the trajectories,
//! and the `train` / `eval` commands (tests/cli_gridworld.rs).
//!
//! Numbers measured with the shipped set (seed 0, 50000 episodes, gamma
//! 0.9, Boltzmann tau 0.1, alpha 1), L = mean P(pi_R | s, a) along the
//! trajectory, original -> legible:
//!
//! | start          | g0              | g1              | g2              |
//! |----------------|-----------------|-----------------|-----------------|
//! | corner (6,0)   | 0.5274 = 0.5274 | 0.4291 -> 0.4347 | 0.5274 = 0.5274 |
//! | centre (3,3)   | 0.5491 -> 0.5666 | 0.4901 -> 0.4669 | 0.5666 = 0.5666 |
//! | all 46 starts  | 0.5578 -> 0.5744 | 0.4995 -> 0.4864 | 0.5744 = 0.5744 |
//!
//! So "L rises for every goal and strictly for at least two" holds from no
//! single start cell: the legible g1 walks the diagonal, which the paper
//! describes, but its per-step choice gives up the top wall, where the
//! original's steps are the most legible ones (see the README).

use std::path::PathBuf;

use candle_core::Device;
use legible_experiments::gridworld::{
    self, adjacent, cell, evaluate, optimal_q, train, Evaluation, TrainConfig, CENTRE_START, CORNER_START,
    GOALS, N_ACTIONS, N_STATES,
};
use legible_head::{LegibilityHead, ObserverModel};
use legible_policy::PolicySet;

fn shipped() -> PathBuf {
    legible_testing::models().join("gridworld/set.toml")
}

fn set() -> PolicySet {
    PolicySet::load(&shipped(), &Device::Cpu).expect("the shipped grid-world set loads")
}

fn eval_with(alpha: f64) -> Evaluation {
    let set = set();
    let head = set.head(Some(alpha)).unwrap();
    evaluate(&set, &head).unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-gridworld-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn l(eval: &Evaluation, goal: usize, start: usize) -> (f64, f64) {
    let g = &eval.goals[goal];
    (
        g.original(start).unwrap().legibility.unwrap(),
        g.legible_from(start).unwrap().legibility.unwrap(),
    )
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let short = |seed| TrainConfig {
        seed,
        episodes: 300,
        ..TrainConfig::default()
    };
    let (a, ra) = train(&short(7)).unwrap();
    let (b, rb) = train(&short(7)).unwrap();
    assert_eq!(a, b);
    assert_eq!(ra, rb);
    // Short runs have not converged, so the seed shows.
    let (c, _) = train(&short(8)).unwrap();
    assert_ne!(a, c);
}

#[test]
fn default_training_converges_to_the_optimal_values_and_the_shipped_set_is_its_output() {
    let cfg = TrainConfig::default();
    let (tables, report) = train(&cfg).unwrap();
    assert_eq!(report.max_error, vec![0.0; 3], "exact in f32");
    assert!(report.success.iter().all(|&s| s > 0.99), "{:?}", report.success);
    for t in &tables {
        let best: Vec<f32> = optimal_q(t.goal, cfg.discount)
            .iter()
            .map(|&x| x as f32)
            .collect();
        assert_eq!(t.values, best);
    }
    // models/gridworld is what `legible train gridworld` writes.
    let dir = shipped().parent().unwrap().to_path_buf();
    for (i, t) in tables.iter().enumerate() {
        let q = legible_core::arrays::read(&dir.join(format!("g{i}.npy")))
            .unwrap()
            .remove(0)
            .1;
        assert_eq!(q.dims(), [N_STATES, N_ACTIONS]);
        let v = q.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert_eq!(v, t.values, "models/gridworld/g{i}.npy");
    }
    let states = legible_core::arrays::read(&dir.join("states.npy"))
        .unwrap()
        .remove(0)
        .1;
    let states = states.to_vec1::<i64>().unwrap();
    assert_eq!(states, (0..N_STATES as i64).collect::<Vec<_>>());
}

#[test]
fn original_policies_reach_their_goal_from_every_cell_vertically_first() {
    let eval = eval_with(1.0);
    for g in &eval.goals {
        for s in (0..N_STATES).filter(|&s| s != g.goal) {
            let t = g.original(s).unwrap().trajectory;
            assert!(t.reached, "{} from {s}", g.name);
            assert_eq!(
                t.actions.len(),
                gridworld::distance(s, g.goal),
                "{} from {s}: a shortest path",
                g.name
            );
        }
    }
    // Ties go to the lowest action index (up, down, left, right): the
    // original policies move vertically to the top or bottom wall first,
    // then walk along it.
    let arrows: Vec<String> = eval
        .goals
        .iter()
        .map(|g| gridworld::arrows(&g.greedy, g.goal).join("/"))
        .collect();
    assert_eq!(
        arrows[1],
        "> > > > > > */^ ^ ^ ^ ^ ^ ^/^ ^ ^ ^ ^ ^ ^/^ ^ ^ ^ ^ ^ ^/^ ^ ^ ^ ^ ^ ^/^ ^ ^ ^ ^ ^ ^/^ ^ ^ ^ ^ ^ ^"
    );
    assert_eq!(
        arrows[2],
        "v v v v v v v/v v v v v v v/v v v v v v v/v v v v v v v/v v v v v v v/v v v v v v v/> > > > > > *"
    );
}

#[test]
fn with_alpha_zero_the_legible_policy_is_the_greedy_one() {
    let eval = eval_with(0.0);
    for g in &eval.goals {
        assert_eq!(g.legible, g.greedy, "{}", g.name);
        assert_eq!(g.p_legible, g.p_greedy, "{}", g.name);
    }
}

#[test]
fn legible_policies_reach_their_goal_from_every_cell() {
    let eval = eval_with(1.0);
    for g in &eval.goals {
        for s in (0..N_STATES).filter(|&s| s != g.goal) {
            let t = g.legible_from(s).unwrap().trajectory;
            assert!(t.reached, "{} from {s}: {:?}", g.name, t.states);
            // It never gives up optimality here: every step is a shortest-path step.
            assert_eq!(
                t.actions.len(),
                gridworld::distance(s, g.goal),
                "{} from {s}",
                g.name
            );
        }
    }
}

#[test]
fn legible_policies_approach_along_the_disambiguating_wall() {
    let eval = eval_with(1.0);
    // g0 (top-left): the original walks the top wall, which g1's policy
    // also walks; the legible one goes to the left wall first, which only
    // g0's policy walks up.
    let g0 = &eval.goals[0];
    let first_wall = |states: &[usize]| {
        states
            .iter()
            .map(|&s| cell(s))
            .find(|&(r, c)| r == 0 || c == 0)
            .unwrap()
    };
    let orig = g0.original(CENTRE_START).unwrap().trajectory;
    let leg = g0.legible_from(CENTRE_START).unwrap().trajectory;
    assert_eq!(first_wall(&orig.states), (0, 3), "original reaches the top wall");
    assert_eq!(first_wall(&leg.states), (3, 0), "legible reaches the left wall");
    assert_eq!(gridworld::arrows(&g0.legible, g0.goal)[3], "^ < < < < < <");
    // g2 (bottom-right): the original already goes down, the one direction
    // no other goal's policy takes, to the bottom wall; the legible policy
    // is the same in every cell but the goal's own (terminal, all-zero) row.
    let g2 = &eval.goals[2];
    let differ: Vec<usize> = (0..N_STATES).filter(|&s| g2.legible[s] != g2.greedy[s]).collect();
    assert_eq!(differ, vec![GOALS[2]]);
}

#[test]
fn the_middle_goal_walks_the_middle_away_from_the_other_goals() {
    let eval = eval_with(1.0);
    let g1 = &eval.goals[1];
    let others = [GOALS[0], GOALS[2]];
    let near_other = |s: usize| others.iter().any(|&o| s == o || adjacent(s, o));
    for start in [CORNER_START, CENTRE_START] {
        let t = g1.legible_from(start).unwrap().trajectory;
        assert!(t.reached);
        assert!(
            !t.states.iter().any(|&s| near_other(s)),
            "from {start}: {:?}",
            t.states
        );
        // It stays on or next to the anti-diagonal r + c = 6.
        assert!(
            t.states.iter().all(|&s| {
                let (r, c) = cell(s);
                (5..=6).contains(&(r + c))
            }),
            "from {start}: {:?}",
            t.states
        );
    }
    // The original from the empty corner walks up the left wall through
    // g0's own cell.
    let t = g1.original(CORNER_START).unwrap().trajectory;
    assert!(t.states.contains(&GOALS[0]), "{:?}", t.states);
}

#[test]
fn legibility_along_the_trajectories_as_measured() {
    let eval = eval_with(1.0);
    let near = |x: f64, want: f64| (x - want).abs() < 5e-4;
    // From the empty corner: no goal loses, g1 gains.
    let corner: Vec<(f64, f64)> = (0..3).map(|g| l(&eval, g, CORNER_START)).collect();
    for (g, &(o, lg)) in corner.iter().enumerate() {
        assert!(lg >= o, "g{g} from the corner: {o} -> {lg}");
    }
    assert!(
        near(corner[0].0, 0.5274) && corner[0].1 == corner[0].0,
        "{corner:?}"
    );
    assert!(
        near(corner[1].0, 0.4291) && near(corner[1].1, 0.4347),
        "{corner:?}"
    );
    assert!(
        near(corner[2].0, 0.5274) && corner[2].1 == corner[2].0,
        "{corner:?}"
    );
    // From the centre: g0 gains, g2 is unchanged, g1 loses (its original
    // reaches the top wall sooner, where its steps are the most legible).
    let centre: Vec<(f64, f64)> = (0..3).map(|g| l(&eval, g, CENTRE_START)).collect();
    assert!(
        near(centre[0].0, 0.5491) && near(centre[0].1, 0.5666),
        "{centre:?}"
    );
    assert!(
        near(centre[1].0, 0.4901) && near(centre[1].1, 0.4669),
        "{centre:?}"
    );
    assert!(
        near(centre[2].0, 0.5666) && centre[2].1 == centre[2].0,
        "{centre:?}"
    );
    // Over episodes from all 46 non-goal cells.
    let all: Vec<(f64, f64)> = eval.goals.iter().map(|g| g.mean_over_starts().unwrap()).collect();
    assert!(near(all[0].0, 0.5578) && near(all[0].1, 0.5744), "{all:?}");
    assert!(near(all[1].0, 0.4995) && near(all[1].1, 0.4864), "{all:?}");
    assert!(near(all[2].0, 0.5744) && all[2].1 == all[2].0, "{all:?}");
}

#[test]
fn no_single_start_cell_raises_l_for_every_goal_and_strictly_for_two() {
    // The claim the issue expected, checked from every start: it does not
    // hold for this environment (the README says so).
    let eval = eval_with(1.0);
    for start in (0..N_STATES).filter(|s| !GOALS.contains(s)) {
        let ls: Vec<(f64, f64)> = (0..3).map(|g| l(&eval, g, start)).collect();
        let never_worse = ls.iter().all(|&(o, lg)| lg >= o);
        let strictly = ls.iter().filter(|&&(o, lg)| lg > o).count();
        assert!(!(never_worse && strictly >= 2), "from {start}: {ls:?}");
    }
}

#[test]
fn the_observer_temperature_matters_below_tau_0_05() {
    // Why set.toml says tau = 0.1: at tau = 0.02 the legible g1 bumps into
    // the wall in the empty corner for ever (a bump is what g1's flatter,
    // far-from-goal distribution explains best).
    let set = set();
    let head = LegibilityHead::new(ObserverModel::Boltzmann { tau: 0.02 }, 1.0).unwrap();
    let eval = evaluate(&set, &head).unwrap();
    let t = eval.goals[1].legible_from(CORNER_START).unwrap().trajectory;
    assert!(!t.reached, "{:?}", t.states);
    for tau in [0.05, 0.1, 0.2, 0.5, 1.0] {
        let head = LegibilityHead::new(ObserverModel::Boltzmann { tau }, 1.0).unwrap();
        let eval = evaluate(&set, &head).unwrap();
        for g in &eval.goals {
            for s in (0..N_STATES).filter(|&s| s != g.goal) {
                assert!(
                    g.legible_from(s).unwrap().trajectory.reached,
                    "tau {tau}: {} from {s}",
                    g.name
                );
            }
        }
    }
}

#[test]
fn the_text_output_shows_both_policies() {
    let text = eval_with(1.0).text(&[CORNER_START]).unwrap();
    assert!(text.contains("g1 (goal (0,6))"), "{text}");
    assert!(text.contains("  > > > > > > *   > > > > > > *"), "{text}");
    assert!(text.contains("  ^ ^ ^ ^ ^ ^ ^   > > ^ ^ ^ ^ ^"), "{text}");
    assert!(text.contains("legible  12 steps ^>^>^>^>^>^>"), "{text}");
}

#[test]
fn a_set_of_the_wrong_shape_is_refused() {
    let dir = tmp("wrong");
    std::fs::create_dir_all(&dir).unwrap();
    let base = shipped().parent().unwrap().to_path_buf();
    for f in ["g0.npy", "g1.npy"] {
        std::fs::copy(base.join(f), dir.join(f)).unwrap();
    }
    let toml =
        "[[policy]]\nname = \"g0\"\ntable = \"g0.npy\"\n[[policy]]\nname = \"g1\"\ntable = \"g1.npy\"\n";
    std::fs::write(dir.join("set.toml"), toml).unwrap();
    let set = PolicySet::load(&dir.join("set.toml"), &Device::Cpu).unwrap();
    let err = evaluate(&set, &set.head(None).unwrap()).unwrap_err();
    assert!(err.to_string().contains("needs 3 Q-tables"), "{err}");
    assert!(eval_with(1.0).goals[0].original(49).is_err());
}
