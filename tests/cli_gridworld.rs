//! The grid-world's `train` / `eval` commands as a user runs them: the set
//! and the PNG they write (its size and pixels), bad arguments. The
//! experiment itself: crates/experiments/tests/gridworld.rs.

use std::path::{Path, PathBuf};

use legible::experiments::gridworld::{figure, GOALS};

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-gridworld-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
    assert_eq!(&bytes[12..16], b"IHDR");
    let be = |i: usize| u32::from_be_bytes(bytes[i..i + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn train_then_eval_commands_write_the_set_and_a_png() {
    let dir = tmp("trained");
    let o = legible_testing::legible_command!()
        .args([
            "train",
            "gridworld",
            "--seed",
            "3",
            "--out",
            dir.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for f in ["g0.npy", "g1.npy", "g2.npy", "states.npy", "set.toml"] {
        assert!(dir.join(f).exists(), "{f}");
    }
    let png = tmp("gridworld.png");
    let o = legible_testing::legible_command!()
        .args(["eval", "gridworld", "--policies"])
        .arg(dir.join("set.toml"))
        .arg("--out")
        .arg(&png)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("from (6,0) legible  12 steps ^>^>^>^>^>^>"), "{out}");
    let (w, h) = figure::size(3);
    assert_eq!(png_size(&png), (w, h));
}

#[test]
fn eval_command_on_the_shipped_set_and_bad_arguments() {
    let png = tmp("shipped.png");
    let o = legible_testing::legible_command!()
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "gridworld", "--out"])
        .arg(&png)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (w, h) = figure::size(3);
    assert_eq!(png_size(&png), (w, h));
    // The figure's pixels: red goal dots in the pursued goals' cells.
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    reader.next_frame(&mut buf).unwrap();
    let px = |(x, y): (u32, u32)| {
        let i = (y as usize * w as usize + x as usize) * 3;
        [buf[i], buf[i + 1], buf[i + 2]]
    };
    for (row, &goal) in GOALS.iter().enumerate() {
        for col in 0..2 {
            let (x, y) = figure::cell_centre(row, col, goal);
            assert_eq!(px((x, y)), [220, 30, 30], "goal {row}, panel {col}");
            // The dot is a disc about a quarter of a cell across.
            let r = figure::CELL / 5;
            for p in [(x - r, y), (x + r, y), (x, y - r), (x, y + r)] {
                assert_eq!(px(p), [220, 30, 30], "goal {row}, panel {col}, {p:?}");
            }
        }
    }
    // The title and the legend are text: dark pixels in the title row and
    // in the legend's row, where no panel is.
    let dark = |y0: u32, y1: u32| {
        (y0..y1)
            .flat_map(|y| (0..w).map(move |x| (x, y)))
            .filter(|&p| px(p).iter().all(|&v| v < 100))
            .count()
    };
    assert!(dark(0, figure::TITLE) > 200, "no title");
    assert!(dark(h - figure::LEGEND - figure::MARGIN, h) > 200, "no legend");
    let o = legible_testing::legible_command!()
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "gridworld", "--start", "49", "--out"])
        .arg(tmp("bad.png"))
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a cell"));
}
