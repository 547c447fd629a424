//! `legible convert` as a user runs it: exit status 0 on success and 2 on a
//! refusal, the default output name, never over an existing file. What it
//! converts (tests/fixtures/pytorch, scripts/make_pytorch_fixtures.py):
//! crates/torch/tests/convert.rs.

use std::path::{Path, PathBuf};
use std::process::Output;

use legible_testing::assert_same_safetensors;

const PWNED: &str = "/tmp/pwned_legible";

fn pt(name: &str) -> PathBuf {
    legible_testing::fixtures().join("pytorch").join(name)
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-convert-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn legible(args: &[&str]) -> Output {
    legible_testing::legible_command!()
        .args(args)
        .output()
        .expect("runs the binary")
}

#[test]
fn cli_exit_status_is_0_on_success_and_2_on_refusal() {
    let out = tmp("cli.safetensors");
    let (input, out_s) = (pt("checkpoint.pt"), out.to_str().unwrap().to_string());
    let o = legible(&[
        "convert",
        input.to_str().unwrap(),
        "--out",
        &out_s,
        "--dtype",
        "f32",
    ]);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert_eq!(o.status.code(), Some(0), "{stderr}");
    assert!(
        stdout.contains("6 tensors, 234 parameters, dtypes F32 x6"),
        "{stdout}"
    );
    assert!(stdout.contains(&out_s), "{stdout}");
    assert!(
        stderr.contains("note: using the state dict under 'model'"),
        "{stderr}"
    );
    assert_same_safetensors(&out, &pt("qnet.safetensors"));

    let _ = std::fs::remove_file(PWNED);
    for (args, want) in [
        (vec!["convert", "malicious.pt"], "never runs pickled code"),
        (vec!["convert", "not_pickle.pt"], "not a PyTorch file"),
        (
            vec!["convert", "qnet.pt", "--dtype", "int3"],
            "invalid argument '--dtype'",
        ),
        (
            vec!["convert", "checkpoint.pt", "--key", "optimizer.param_groups"],
            "not a dict of tensors",
        ),
    ] {
        let mut args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        args[1] = pt(&args[1]).to_str().unwrap().to_string();
        args.extend([
            "--out".to_string(),
            tmp("cli-err.safetensors").to_str().unwrap().to_string(),
        ]);
        let a: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        let o = legible(&a);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {stderr}");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
    }
    assert!(!Path::new(PWNED).exists());

    // Without --out: MODEL.safetensors, never over an existing file.
    let copy = tmp("default-out.pt");
    std::fs::copy(pt("qnet.pt"), &copy).unwrap();
    let _ = std::fs::remove_file(copy.with_extension("safetensors"));
    assert_eq!(
        legible(&["convert", copy.to_str().unwrap()]).status.code(),
        Some(0)
    );
    assert_same_safetensors(&copy.with_extension("safetensors"), &pt("qnet.safetensors"));
    let o = legible(&["convert", copy.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("exists: name it with --out"));
}
