//! What the experiments' commands report, as a user runs them: `eval
//! tunnel --json` names its whole configuration, seed and commit, and the
//! paper's numbers only for the paper's configuration; the figures have
//! the sizes their layout promises (decoded from the PNG); progress bars
//! stay off stderr when it is not a terminal; a training run stopped by
//! its time limit says so.

use std::path::{Path, PathBuf};
use std::process::Output;

use legible::experiments::tunnel::figure;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn legible(args: &[&str]) -> Output {
    let o = legible_testing::legible_command!()
        .current_dir(root())
        .args(args)
        .output()
        .expect("runs the binary");
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

fn json_lines(o: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("each line is one JSON object"))
        .collect()
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-reports-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// Width, height and RGB pixels of a PNG file.
fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width, info.height, buf)
}

#[test]
fn eval_json_of_the_paper_configuration_carries_it_and_the_paper_numbers() {
    let o = legible(&[
        "eval",
        "tunnel",
        "--episodes",
        "2",
        "--alpha",
        "0,1,0.3",
        "--seed",
        "7",
        "--no-figures",
        "--json",
    ]);
    let lines = json_lines(&o);
    assert_eq!(lines.len(), 3);
    for (line, alpha) in lines.iter().zip([0.0, 1.0, 0.3]) {
        assert_eq!(line["alpha"], alpha);
        for key in [
            "reward_ratio_own",
            "reward_ratio_other",
            "success",
            "legibility",
            "legibility_ceiling",
        ] {
            assert!(line[key].is_f64(), "{key}: {line}");
        }
        let run = &line["run"];
        assert_eq!(run["experiment"], "tunnel");
        assert_eq!(run["seed"], 7);
        assert_eq!(run["comparison"], "paper", "{run}");
        assert_eq!(run["differs_from_paper"], serde_json::json!([]));
        let commit = run["commit"].as_str().unwrap();
        assert!(commit == "unknown" || commit.len() == 40, "{commit}");
        assert_eq!(commit, legible::build_info::COMMIT);
        assert_eq!(run["dirty"].as_bool(), legible::build_info::dirty());
        let cfg = &run["config"];
        assert_eq!(cfg["alphas"], serde_json::json!([0.0, 1.0, 0.3]));
        assert_eq!(cfg["episodes"], 2);
        assert_eq!(cfg["actions"], serde_json::json!({"kind": "argmax"}));
        assert_eq!(
            cfg["observer"],
            serde_json::json!({"kind": "boltzmann", "tau": 0.1})
        );
        assert_eq!(cfg["crashes"], false);
        assert_eq!(cfg["device"], "cpu");
        let t = &cfg["tunnel"];
        for (key, v) in [
            ("length", 200),
            ("width", 12),
            ("sight", 20),
            ("colors", 4),
            ("rects", 5),
            ("obstacles", 10),
        ] {
            assert_eq!(t[key], v, "{key}: {t}");
        }
        assert_eq!(t["steer_cost"], 0.0);
        assert_eq!(cfg["policies"]["path"], "models/tunnel/set.toml");
        assert_eq!(cfg["network"]["path"], "tunnel.safetensors");
        for file in ["policies", "network"] {
            let sha = cfg[file]["sha256"].as_str().unwrap();
            assert!(
                sha.len() == 64 && sha.bytes().all(|b| b.is_ascii_hexdigit()),
                "{sha}"
            );
        }
    }
    // The paper's columns are 0 and 1; it has no alpha = 0.3.
    assert_eq!(lines[0]["paper"]["success"], 0.99);
    assert_eq!(lines[1]["paper"]["legibility_gain"], 1.6);
    assert!(lines[2]["paper"].is_null(), "{}", lines[2]);
}

#[test]
fn eval_json_of_another_configuration_says_how_it_differs_and_cites_no_paper() {
    let o = legible(&[
        "eval",
        "tunnel",
        "--episodes",
        "2",
        "--alpha",
        "0,1",
        "--length",
        "60",
        "--sample",
        "0.5",
        "--no-figures",
        "--json",
    ]);
    let lines = json_lines(&o);
    assert_eq!(lines.len(), 2);
    for line in &lines {
        let run = &line["run"];
        assert!(run["comparison"].is_null(), "{run}");
        assert_eq!(
            run["differs_from_paper"],
            serde_json::json!([
                "length 60 (paper 200)",
                "actions sampled (tau 0.5) (paper argmax)"
            ])
        );
        assert!(line["paper"].is_null(), "{line}");
        assert_eq!(run["config"]["tunnel"]["length"], 60);
        assert_eq!(
            run["config"]["actions"],
            serde_json::json!({"kind": "sampled", "tau": 0.5})
        );
        assert_eq!(run["seed"], 0);
    }
    // The tables of the same run print no paper numbers either.
    let o = legible(&[
        "eval",
        "tunnel",
        "--episodes",
        "2",
        "--alpha",
        "0,1",
        "--length",
        "60",
        "--no-figures",
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("not the paper's configuration (length 60 (paper 200))"),
        "{out}"
    );
    assert!(!out.contains("(paper 0."), "{out}");
}

#[test]
fn eval_tables_of_the_paper_configuration_cite_the_paper() {
    let o = legible(&[
        "eval",
        "tunnel",
        "--episodes",
        "2",
        "--alpha",
        "0,1",
        "--no-figures",
    ]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("the paper's configuration"), "{out}");
    assert!(
        out.contains("(paper 0.99)") && out.contains("(paper 1.6)"),
        "{out}"
    );
}

#[test]
fn tunnel_figures_are_strips_a_person_can_read() {
    let dir = tmp("figures");
    let o = legible(&[
        "eval",
        "tunnel",
        "--episodes",
        "1",
        "--alpha",
        "0",
        "--figure-alpha",
        "0,1",
        "--figure-trials",
        "3",
        "--figures",
        dir.to_str().unwrap(),
    ]);
    let (w, h) = figure::size(200, 12);
    assert_eq!((w, h), (1284, 508));
    for alpha in ["0", "1"] {
        let (pw, ph, rgb) = decode(&dir.join(format!("tunnel_alpha{alpha}.png")));
        assert_eq!((pw, ph), (w, h));
        let px = |(x, y): (u32, u32)| {
            let i = ((y * w + x) * 3) as usize;
            [rgb[i], rgb[i + 1], rgb[i + 2]]
        };
        // Every cell of both strips lies inside the image, and its centre
        // is a cell colour, not the white around the strips.
        for (row, col) in [(0, 0), (11, 99), (0, 100), (11, 199)] {
            let p = figure::cell_centre(12, row, col);
            assert!(p.0 < w && p.1 < h, "{p:?}");
            assert_ne!(px(p), [255, 255, 255], "cell ({row}, {col}) at {p:?}");
        }
        // Title text above the first strip.
        let dark = (0..figure::TITLE)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .filter(|&p| px(p).iter().all(|&v| v < 100))
            .count();
        assert!(dark > 300, "no title: {dark} dark pixels");
    }
    // Figures go to stderr's notes, not into the tables on stdout.
    assert!(String::from_utf8_lossy(&o.stderr).contains("figure: "));
}

#[test]
fn no_progress_bar_when_stderr_is_not_a_terminal() {
    // Without --quiet: stderr is a pipe here, so no bar may be drawn.
    let o = legible(&[
        "eval",
        "tunnel",
        "--episodes",
        "2",
        "--alpha",
        "0,1",
        "--no-figures",
        "--json",
    ]);
    assert_eq!(String::from_utf8_lossy(&o.stderr), "");
    let o = legible(&[
        "bench",
        "tests/fixtures/onnx/cartpole_mlp/legacy.onnx",
        "--batch",
        "1,4",
        "--warmup-ms",
        "1",
        "--min-time-ms",
        "1",
        "--iters",
        "2",
        "--json",
    ]);
    assert_eq!(String::from_utf8_lossy(&o.stderr), "");
    assert_eq!(json_lines(&o).len(), 2);
}

#[test]
fn a_training_run_cut_by_its_time_limit_says_so() {
    let out = tmp("train");
    let o = legible(&[
        "train",
        "tunnel",
        "--out",
        out.to_str().unwrap(),
        "--length",
        "30",
        "--embedding",
        "4",
        "--phi",
        "4,4",
        "--stride",
        "2,2",
        "--psi",
        "8",
        "--envs",
        "2",
        "--batch",
        "8",
        "--buffer",
        "500",
        "--warmup",
        "16",
        "--tunnels",
        "100000",
        "--minutes",
        "0.01",
    ]);
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("stopped at the time limit (0.01 min) after"),
        "{stdout}"
    );
    assert!(stdout.contains("of 100000 tunnels"), "{stdout}");
    assert_eq!(String::from_utf8_lossy(&o.stderr), "", "no bar on a pipe");
    assert!(out.join("tunnel.safetensors").exists());
}
