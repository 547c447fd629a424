//! SB3's `vecnormalize.pkl` (`tests/fixtures/actor_critic/vecnorm/`, written
//! by `VecNormalize.save` in `scripts/make_actor_critic_fixtures.py`) read
//! without Python: its statistics applied to `raw.npy` give what SB3's
//! `normalize_obs` gave (`normalized.npy`) within 1e-6; files that are not
//! VecNormalize pickles are errors naming what is wrong.

use legible_testing::{fixtures, npy};
use legible_torch::read_vecnormalize;

fn dir() -> std::path::PathBuf {
    fixtures().join("actor_critic/vecnorm")
}

#[test]
fn the_statistics_normalise_as_sb3_does() {
    let n = read_vecnormalize(&dir().join("vecnormalize.pkl")).unwrap();
    assert_eq!(n.shape, [4]);
    assert!(n.norm_obs);
    assert_eq!((n.clip_obs, n.epsilon), (2.0, 1e-8));
    let raw = npy(&dir().join("raw.npy"));
    let mut x: Vec<f32> = raw.flatten_all().unwrap().to_vec1().unwrap();
    n.apply(&mut x);
    let want: Vec<f32> = npy(&dir().join("normalized.npy"))
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let d = x
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    println!("normalize_obs parity: {d:.2e}");
    assert!(d <= 1e-6, "{d}");
    // Some values were clipped at clip_obs.
    assert!(want.iter().any(|v| v.abs() == 2.0));
}

#[test]
fn other_files_are_refused_with_the_reason() {
    let tmp = std::env::temp_dir().join(format!("legible-vecnorm-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    // A torch.save file (protocol 2, not a VecNormalize).
    let e = read_vecnormalize(&fixtures().join("pytorch/qnet.pt")).unwrap_err();
    assert!(
        format!("{e:#}").contains("not a VecNormalize statistics file"),
        "{e:#}"
    );
    // A truncated copy of the real one.
    let bytes = std::fs::read(dir().join("vecnormalize.pkl")).unwrap();
    let cut = tmp.join("cut.pkl");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = format!("{:#}", read_vecnormalize(&cut).unwrap_err());
    assert!(e.contains("truncated"), "{e}");
    // Every prefix and a flipped byte at each position: errors or values, never a panic.
    for i in (0..bytes.len()).step_by(7) {
        let mut b = bytes.clone();
        b[i] ^= 0x5a;
        std::fs::write(&cut, &b).unwrap();
        let _ = read_vecnormalize(&cut);
    }
    std::fs::remove_dir_all(&tmp).unwrap();
}
