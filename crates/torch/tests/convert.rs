//! `legible convert`: PyTorch checkpoints (tests/fixtures/pytorch, made by
//! scripts/make_pytorch_fixtures.py) to safetensors, compared tensor by
//! tensor and byte for byte with what PyTorch's safetensors wrote; and the
//! files it must refuse, with what the error says. The malicious fixtures
//! pickle `os.system("touch /tmp/pwned_legible")`: it must never run. The
//! command's exit codes: tests/cli_convert.rs.

use std::path::{Path, PathBuf};

use legible_testing::assert_same_safetensors;
use legible_torch::{self as convert, Options};
use safetensors::{Dtype, SafeTensors};

const PWNED: &str = "/tmp/pwned_legible";

fn pt(name: &str) -> PathBuf {
    legible_testing::fixtures().join("pytorch").join(name)
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("legible-convert-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn opts(key: Option<&str>) -> Options {
    Options {
        key: key.map(str::to_string),
        ..Options::default()
    }
}

/// Convert `input` with `o` and compare with the reference `.safetensors`.
fn converts_to(input: &Path, o: &Options, reference: &Path) -> convert::Summary {
    let out = tmp(&format!(
        "{}-{}.safetensors",
        input.file_stem().unwrap().to_str().unwrap(),
        rand_suffix()
    ));
    let s = convert::convert(input, &out, o).unwrap_or_else(|e| panic!("{}: {e}", input.display()));
    assert_same_safetensors(&out, reference);
    s
}

fn rand_suffix() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static N: AtomicU64 = AtomicU64::new(0);
    N.fetch_add(1, Ordering::Relaxed)
}

fn error(input: &Path, o: &Options) -> String {
    let out = tmp(&format!("err-{}.safetensors", rand_suffix()));
    let e = convert::convert(input, &out, o).expect_err("must be refused");
    assert!(!out.exists(), "no output on error");
    format!("{e:#}")
}

#[test]
fn a_cleanrl_state_dict_converts_exactly() {
    let s = converts_to(&pt("qnet.pt"), &opts(None), &pt("qnet.safetensors"));
    assert_eq!(
        (s.tensors, s.parameters, s.key),
        (6, 16 * 4 + 16 + 8 * 16 + 8 + 2 * 8 + 2, None)
    );
    assert_eq!(s.dtypes.get("F32"), Some(&6));
}

#[test]
fn the_shipped_cartpole_checkpoint_matches_its_safetensors() {
    let dir = legible_testing::models().join("cartpole");
    let s = converts_to(
        &dir.join("cartpole.pt"),
        &opts(None),
        &dir.join("cartpole.safetensors"),
    );
    assert_eq!(s.parameters, 4 * 120 + 120 + 120 * 84 + 84 + 84 * 2 + 2);
}

#[test]
fn a_checkpoint_dict_is_found_under_model_or_the_key_given() {
    let s = converts_to(&pt("checkpoint.pt"), &opts(None), &pt("qnet.safetensors"));
    assert_eq!(s.key.as_deref(), Some("model"));
    assert!(
        s.notes.iter().any(|n| n.contains("under 'model'")),
        "{:?}",
        s.notes
    );
    converts_to(
        &pt("checkpoint.pt"),
        &opts(Some("model")),
        &pt("qnet.safetensors"),
    );

    let e = error(&pt("checkpoint.pt"), &opts(Some("nope")));
    assert!(e.contains("no key 'nope' at the top level"), "{e}");
    assert!(
        e.contains("args (a dict of 2), epoch (an int), model (a dict of 6), optimizer (a dict of 2)"),
        "{e}"
    );
    let e = error(&pt("checkpoint.pt"), &opts(Some("args")));
    assert!(
        e.contains("no tensors under key 'args'; keys found: env_id (a str), lr (a float)"),
        "{e}"
    );
    let e = error(&pt("checkpoint.pt"), &opts(Some("epoch")));
    assert!(e.contains("'epoch' is an int, not a dict of tensors"), "{e}");
}

#[test]
fn nested_dicts_take_a_dotted_key() {
    let s = converts_to(&pt("nested.pt"), &opts(None), &pt("qnet.safetensors"));
    assert_eq!(s.key.as_deref(), Some("policy.q_net"));
    converts_to(
        &pt("nested.pt"),
        &opts(Some("policy.q_net")),
        &pt("qnet.safetensors"),
    );
    // One level up, the names are flattened: q_net.network.0.weight ...
    let o = Options {
        key: Some("policy".into()),
        prefix: Some("q_net".into()),
        strip_prefix: true,
        ..Options::default()
    };
    converts_to(&pt("nested.pt"), &o, &pt("qnet.safetensors"));
    let e = error(&pt("nested.pt"), &opts(Some("policy.q_net.network.0.weight")));
    assert!(
        e.contains("'policy.q_net.network.0.weight' is a tensor, not a dict of tensors"),
        "{e}"
    );
}

#[test]
fn a_dqn_pair_prefers_the_online_network_and_says_so() {
    let s = converts_to(&pt("dqn_pair.pt"), &opts(None), &pt("qnet.safetensors"));
    assert_eq!(s.key.as_deref(), Some("q_network"));
    assert!(
        s.notes.iter().any(|n| n.contains("also found: 'target_network'")),
        "{:?}",
        s.notes
    );
    converts_to(
        &pt("dqn_pair.pt"),
        &opts(Some("target_network")),
        &pt("dqn_target.safetensors"),
    );
}

#[test]
fn an_sb3_policy_gives_its_online_network_under_a_prefix() {
    let o = Options {
        prefix: Some("q_net".into()),
        strip_prefix: true,
        ..Options::default()
    };
    converts_to(&pt("sb3_policy.pt"), &o, &pt("sb3_q_net.safetensors"));
    // A zip with SB3's entries whose `data` is not what SB3 writes (real
    // archives: tests/checkpoints.rs).
    let e = error(&pt("sb3_model.zip"), &opts(None));
    assert!(e.contains("policy_class.__module__"), "{e}");
}

#[test]
fn several_unnamed_state_dicts_need_a_key() {
    let e = error(&pt("no_candidate.pt"), &opts(None));
    assert!(
        e.contains("2 state dicts found: 'actor', 'critic'; choose one with --key"),
        "{e}"
    );
    converts_to(
        &pt("no_candidate.pt"),
        &opts(Some("actor")),
        &pt("qnet.safetensors"),
    );
}

#[test]
fn dtypes_are_kept_or_cast_to_f32() {
    let s = converts_to(&pt("f16.pt"), &opts(None), &pt("f16.safetensors"));
    assert_eq!(s.dtypes.get("F16"), Some(&6));
    let f32 = Options {
        dtype: Some(Dtype::F32),
        ..Options::default()
    };
    converts_to(&pt("f16.pt"), &f32, &pt("f16_as_f32.safetensors"));
    let s = converts_to(&pt("dtypes.pt"), &opts(None), &pt("dtypes.safetensors"));
    for d in [
        "F32", "F64", "F16", "BF16", "I64", "I32", "I16", "I8", "U8", "BOOL",
    ] {
        assert!(s.dtypes.contains_key(d), "{d}: {:?}", s.dtypes);
    }
    converts_to(&pt("dtypes.pt"), &f32, &pt("dtypes_as_f32.safetensors"));
}

#[test]
fn views_of_shared_and_non_contiguous_storages_come_out_right() {
    // Transposed, row and strided slices of one storage, a broadcast, chunks
    // of a fused weight, a permuted 3-D tensor, a 0-d element view.
    let s = converts_to(&pt("views.pt"), &opts(None), &pt("views.safetensors"));
    assert_eq!(s.tensors, 9);
    // The fixture really holds such views (torch.save did not copy them).
    let a = convert::Archive::open(&pt("views.pt")).unwrap();
    let mut refs = Vec::new();
    convert::select::flatten(&a.root, "", &mut refs, &mut Vec::new()).unwrap();
    let get = |n: &str| refs.iter().find(|(name, _)| name == n).unwrap().1;
    let t = get("transposed.weight");
    assert_eq!(
        (t.shape.as_slice(), t.stride.as_slice()),
        (&[6, 4][..], &[1, 6][..])
    );
    let (rows, cols, el) = (get("rows"), get("cols_step2"), get("element"));
    assert_eq!(
        (rows.offset, cols.stride.as_slice(), el.offset),
        (6, &[6, 2][..], 23)
    );
    assert!([rows, cols, el]
        .iter()
        .all(|v| v.storage == t.storage && v.storage_numel == 24));
    assert_eq!(get("broadcast").stride, [0, 1]);
    assert_eq!(get("attn.v").offset, 24);
}

#[test]
fn parameters_and_the_legacy_format_are_read() {
    converts_to(&pt("params.pt"), &opts(None), &pt("params.safetensors"));
    let s = converts_to(&pt("legacy.pt"), &opts(None), &pt("qnet.safetensors"));
    assert_eq!(s.format, convert::Format::Legacy);
}

#[test]
fn prefix_keeps_and_strips_key_prefixes() {
    let o = Options {
        prefix: Some("network.4".into()),
        strip_prefix: true,
        ..Options::default()
    };
    let out = tmp("prefix.safetensors");
    let s = convert::convert(&pt("qnet.pt"), &out, &o).unwrap();
    assert_eq!(s.tensors, 2);
    let bytes = std::fs::read(&out).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut names = st.names();
    names.sort();
    assert_eq!(names, ["bias", "weight"]);
    let o = Options {
        prefix: Some("q_net".into()),
        ..Options::default()
    };
    let e = error(&pt("qnet.pt"), &o);
    assert!(
        e.contains("no tensor names start with 'q_net.'; they start with: network"),
        "{e}"
    );
    let o = Options {
        strip_prefix: true,
        ..Options::default()
    };
    assert!(error(&pt("qnet.pt"), &o).contains("needs --prefix"));
}

#[test]
fn pickled_code_is_never_run() {
    let _ = std::fs::remove_file(PWNED);
    for (file, want) in [
        (
            "malicious.pt",
            "'evil' is a pickled call to posix.system (never run), not a tensor",
        ),
        (
            "malicious_legacy.pt",
            "'evil' is a pickled call to posix.system (never run)",
        ),
        (
            "malicious_top.pt",
            "the top-level object is a pickled call to posix.system (never run)",
        ),
        ("malicious.pkl", "a plain pickle.dump, not torch.save"),
    ] {
        let e = error(&pt(file), &opts(None));
        assert!(e.contains(want), "{file}: {e}");
        assert!(!Path::new(PWNED).exists(), "{file} ran its payload");
    }
    // Beside the state dict, it is ignored (and named in a note).
    let s = converts_to(&pt("malicious_outside.pt"), &opts(None), &pt("qnet.safetensors"));
    assert!(
        s.notes.iter().any(|n| n.contains("never run: posix.system")),
        "{:?}",
        s.notes
    );
    assert!(!Path::new(PWNED).exists());
}

#[test]
fn unreadable_files_say_what_they_are() {
    for (file, want) in [
        ("truncated.pt", "truncated or corrupt zip archive"),
        (
            "truncated_legacy.pt",
            "legacy torch.save file: truncated: storage",
        ),
        (
            "short_storage.pt",
            "storage '0' (zip entry qnet/data/0) holds 252 bytes but the pickle declares 64 F32 elements (256 bytes)",
        ),
        (
            "not_pickle.pt",
            "not a PyTorch file: it starts with bytes 74 68 69 73",
        ),
        (
            "list_top.pt",
            "the top-level object is a list of 2, not a dict of tensors",
        ),
        (
            "whole_module.pt",
            "a pickled __main__.QNetwork object (never built)",
        ),
        ("torchscript.pt", "a TorchScript archive"),
        ("protocol4.pt", "pickle opcode 0x95 FRAME (pickle protocol 4+)"),
        ("qnet.safetensors", "looks like a safetensors file already"),
        ("missing.pt", "cannot read"),
    ] {
        let e = error(&pt(file), &opts(None));
        assert!(e.contains(want), "{file}: {e}");
    }
}

#[test]
fn mutated_files_are_errors_not_panics() {
    // Legacy files have no checksums, so byte flips, cuts and insertions
    // reach the pickle scan, candle's interpreter and the storage reader.
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut next = |n: usize| {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 33) as usize) % n.max(1)
    };
    let (mut ok, mut refused) = (0, 0);
    for round in 0..400 {
        let src = ["legacy.pt", "malicious_legacy.pt", "qnet.pt", "views.pt"][round % 4];
        let mut b = std::fs::read(pt(src)).unwrap();
        for _ in 0..1 + next(4) {
            let i = next(b.len());
            match next(3) {
                0 => b[i] = next(256) as u8,
                1 => drop(b.drain(i..(i + 1 + next(8)).min(b.len()))),
                _ => b.insert(i, next(256) as u8),
            }
        }
        let path = tmp(&format!("mutated-{round}.pt"));
        std::fs::write(&path, &b).unwrap();
        match convert::read_state_dict(&path, None) {
            Ok(_) => ok += 1,
            Err(legible_torch::Error::Convert { .. }) => refused += 1,
            Err(e) => panic!("round {round} ({src}): not a Convert error: {e}"),
        }
        std::fs::remove_file(&path).unwrap();
    }
    assert!(refused > 300, "{ok} read, {refused} refused");
    assert!(!Path::new(PWNED).exists());
}
