//! `--output` picks its format by extension (.npy, .npz, .csv, .json) and
//! refuses any other; `act --json` carries the state index and Q-values;
//! a missing file's error says the OS reason once.

use std::path::PathBuf;
use std::process::Output;

fn legible(args: &[&str]) -> Output {
    legible_testing::legible_command!()
        .args(args)
        .output()
        .expect("runs the binary")
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-cli-outputs-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn path(p: &std::path::Path) -> &str {
    p.to_str().unwrap()
}

const SET: &str = "models/cartpole-targets/set.toml";
const STATES: &str = "models/cartpole-targets/states.npy";

fn act(extra: &[&str]) -> Output {
    let (set, states) = (root().join(SET), root().join(STATES));
    let mut args = vec![
        "act",
        "--policies",
        path(&set),
        "--policy",
        "left",
        "--input",
        path(&states),
    ];
    args.extend_from_slice(extra);
    legible(&args)
}

/// `legible qvalues` on the shipped CartPole policy and states, into `out`.
fn cartpole_qvalues(out: &std::path::Path) -> Output {
    let model = root().join("models/cartpole/cartpole.onnx");
    let states = root().join("models/cartpole/states.npy");
    legible(&[
        "qvalues",
        path(&model),
        "--input",
        path(&states),
        "--output",
        path(out),
    ])
}

#[test]
fn qvalues_csv_has_a_header_and_one_row_per_state() {
    let out = tmp("q.csv");
    let o = cartpole_qvalues(&out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 65, "a header and 64 rows");
    assert!(
        lines[0].ends_with("[0],q[1]"),
        "one column per action: {}",
        lines[0]
    );
    let want = legible_testing::npy(&root().join("models/cartpole/qvalues.npy"))
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let first: Vec<f32> = lines[1].split(',').map(|v| v.parse().unwrap()).collect();
    assert_eq!(first.len(), 2);
    for (got, want) in first.iter().zip(&want[..2]) {
        assert!(
            (got - want).abs() <= 1e-4 * want.abs().max(1.0),
            "{got} vs {want}"
        );
    }
}

#[test]
fn unknown_output_extension_is_refused_before_running() {
    let out = tmp("q.txt");
    let o = cartpole_qvalues(&out);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("unknown output format '.txt'") && err.contains(".csv"),
        "{err}"
    );
    assert!(!out.exists());
    let o = act(&["--output", path(&tmp("a.bin"))]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn act_json_lines_carry_the_state_and_its_q_values() {
    let o = act(&["--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(rows.len(), 64);
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(row["state"], i);
        let q = row["q_values"].as_array().unwrap();
        assert_eq!(q.len(), 4, "one row per policy");
        assert_eq!(q[0].as_array().unwrap().len(), 2, "one value per action");
    }
}

#[test]
fn act_output_json_and_csv_hold_every_array() {
    let json = tmp("act.json");
    let o = act(&["--output", path(&json)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "legible_action",
        "greedy_action",
        "q_values",
        "q_leg",
        "posterior_greedy",
        "posterior_legible",
    ] {
        assert_eq!(v[key].as_array().unwrap().len(), 64, "{key}");
    }
    assert_eq!(v["q_values"][0].as_array().unwrap().len(), 4);
    let csv = tmp("act.csv");
    let o = act(&["--output", path(&csv)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&csv).unwrap();
    let header = text.lines().next().unwrap();
    assert!(
        header.starts_with("legible_action,greedy_action,q_values[0][0]"),
        "{header}"
    );
    assert!(header.contains("posterior_legible[3]"), "{header}");
    assert_eq!(text.lines().count(), 65);
}

#[test]
fn a_missing_file_says_why_once() {
    let missing = tmp("nope.toml");
    let states = root().join(STATES);
    let o = legible(&[
        "act",
        "--policies",
        path(&missing),
        "--policy",
        "a",
        "--input",
        path(&states),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err.matches("No such file or directory").count(), 1, "{err}");
}
