//! A bounded mutation test over the committed fixtures (issue 21): every
//! loader (ONNX with external data, npy / npz, safetensors with its spec,
//! torch.save, set TOML) is fed seeded mutants of real files, byte flips,
//! cuts, and numbers swapped for hostile ones (2^31, 2^40, 2^62, -5), under
//! a 256 MiB memory limit. None may panic, abort or hang; each either loads
//! or returns an error. About 20 s in a release build (2,000 mutants); the time
//! box below bounds it on a slow machine.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use candle_core::Device;
use candle_onnx::onnx::ModelProto;
use prost::Message;

/// Mutants per fixture file and per kind of mutation.
const MUTANTS: usize = 100;
/// The most the whole test may take: it stops mutating past it.
const TIME_BOX: Duration = Duration::from_secs(90);

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }

    fn hostile(&mut self) -> i64 {
        [1 << 31, 1 << 40, 1 << 62, -5, 0, i64::MAX][self.below(6)]
    }
}

/// A byte-level mutant: a cut, a few flipped bytes, or a run of decimal
/// digits replaced by a hostile number (what headers and TOML hold).
fn mutate_bytes(rng: &mut Rng, original: &[u8]) -> Vec<u8> {
    let mut b = original.to_vec();
    match rng.below(3) {
        0 => b.truncate(rng.below(b.len())),
        1 => {
            for _ in 0..1 + rng.below(8) {
                let at = rng.below(b.len());
                b[at] = rng.next() as u8;
            }
        }
        _ => {
            let digits: Vec<usize> = (0..b.len()).filter(|&i| b[i].is_ascii_digit()).collect();
            if let Some(&at) = digits.get(rng.below(digits.len())) {
                let end = (at..b.len()).find(|&i| !b[i].is_ascii_digit()).unwrap_or(b.len());
                let n = rng.hostile().to_string();
                b.splice(at..end, n.into_bytes());
            }
        }
    }
    b
}

/// A structural ONNX mutant: hostile dims, int attributes, opsets or
/// external-data offsets, or extra node inputs.
fn mutate_model(rng: &mut Rng, m: &mut ModelProto) {
    let g = m.graph.as_mut().expect("fixtures have graphs");
    match rng.below(5) {
        0 if !g.initializer.is_empty() => {
            let i = rng.below(g.initializer.len());
            let t = &mut g.initializer[i];
            if !t.dims.is_empty() {
                let d = rng.below(t.dims.len());
                t.dims[d] = rng.hostile();
            }
            for e in &mut t.external_data {
                if e.key != "location" {
                    e.value = rng.hostile().to_string();
                }
            }
        }
        1 if !g.node.is_empty() => {
            let n = rng.below(g.node.len());
            for a in &mut g.node[n].attribute {
                a.i = rng.hostile();
                for v in &mut a.ints {
                    *v = rng.hostile();
                }
            }
        }
        2 if !m.opset_import.is_empty() => m.opset_import[0].version = rng.hostile(),
        3 if !g.node.is_empty() => {
            let n = rng.below(g.node.len());
            let first = g.node[n].input.first().cloned().unwrap_or_default();
            g.node[n]
                .input
                .extend(std::iter::repeat_n(first, 1 + rng.below(10)));
        }
        _ => {
            for vi in g.input.iter_mut() {
                if let Some(candle_onnx::onnx::type_proto::Value::TensorType(t)) =
                    vi.r#type.as_mut().and_then(|t| t.value.as_mut())
                {
                    for d in t.shape.iter_mut().flat_map(|s| s.dim.iter_mut()) {
                        d.value = Some(candle_onnx::onnx::tensor_shape_proto::dimension::Value::DimValue(
                            rng.hostile(),
                        ));
                    }
                }
            }
        }
    }
}

/// Runs `f`, failing the test (with `what`) if it panics.
fn survives(what: &str, f: impl FnOnce()) {
    if catch_unwind(AssertUnwindSafe(f)).is_err() {
        panic!("{what} panicked");
    }
}

fn scratch() -> PathBuf {
    let d = std::env::temp_dir().join(format!("legible-mutation-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

#[test]
fn mutated_fixtures_never_panic() {
    legible_core::limits::set_max_memory(256 << 20);
    let start = Instant::now();
    let over = || start.elapsed() > TIME_BOX;
    let mut rng = Rng(0x2545_f491_4f6c_dd1d);
    let dir = scratch();
    let fx = legible_testing::fixtures();
    let mut runs = 0usize;

    // ONNX, structural and byte mutants; the dynamo export reads its
    // external data from the scratch folder.
    std::fs::copy(
        fx.join("onnx/cartpole_mlp/dynamo.onnx.data"),
        dir.join("dynamo.onnx.data"),
    )
    .unwrap();
    for (net, export) in [
        ("cartpole_mlp", "dynamo"),
        ("cartpole_mlp", "legacy"),
        ("tunnel_embed", "legacy"),
        ("nature_cnn", "legacy"),
    ] {
        let original = std::fs::read(fx.join(format!("onnx/{net}/{export}.onnx"))).unwrap();
        let proto = ModelProto::decode(original.as_slice()).unwrap();
        for i in 0..2 * MUTANTS {
            if over() {
                break;
            }
            let bytes = if i.is_multiple_of(2) {
                let mut m = proto.clone();
                mutate_model(&mut rng, &mut m);
                m.encode_to_vec()
            } else {
                mutate_bytes(&mut rng, &original)
            };
            let p = write(&dir, "dynamo.onnx", &bytes);
            survives(&format!("{net}/{export} mutant {i}"), || {
                if let Ok(m) = legible_onnx::OnnxModel::load(&p, &Device::Cpu) {
                    let _ = m.plan.stages(4, |_| 4);
                }
            });
            runs += 1;
        }
    }

    // Arrays, Q-tables and set files, byte and number mutants.
    let arrays = [
        "sets/table0.npy",
        "onnx/cartpole_mlp/input_b5.npy",
        "onnx/ops/batchnorm_inference.npz",
    ];
    for f in arrays {
        let original = std::fs::read(fx.join(f)).unwrap();
        let ext = Path::new(f).extension().unwrap().to_str().unwrap();
        for i in 0..MUTANTS {
            if over() {
                break;
            }
            let p = write(&dir, &format!("a.{ext}"), &mutate_bytes(&mut rng, &original));
            survives(&format!("{f} mutant {i}"), || {
                let _ = legible_core::arrays::read(&p);
            });
            runs += 1;
        }
    }
    for f in [
        "cartpole.toml",
        "tabular.toml",
        "multihead.toml",
        "tunnel_views.toml",
        "grid.toml",
    ] {
        let original = std::fs::read(fx.join("sets").join(f)).unwrap();
        for i in 0..MUTANTS {
            if over() {
                break;
            }
            // Read as if it sat beside the fixtures, so that its models
            // and tables resolve.
            let text = String::from_utf8_lossy(&mutate_bytes(&mut rng, &original)).into_owned();
            let p = fx.join("sets").join(f);
            survives(&format!("sets/{f} mutant {i}"), || {
                if let Ok(cfg) = legible_policy::PolicySetConfig::parse(&text, &p) {
                    let _ = legible_policy::PolicySet::from_config(cfg, &p, &Device::Cpu);
                }
            });
            runs += 1;
        }
    }

    // Safetensors under its spec, and torch.save files.
    let spec: legible_nets::models::ArchSpec =
        toml::from_str("kind = \"mlp\"\ninput = 4\nhidden = [16, 8]\nactions = 2\n").unwrap();
    let st = std::fs::read(fx.join("pytorch/qnet.safetensors")).unwrap();
    for i in 0..MUTANTS {
        if over() {
            break;
        }
        let p = write(&dir, "q.safetensors", &mutate_bytes(&mut rng, &st));
        survives(&format!("qnet.safetensors mutant {i}"), || {
            let _ = legible_nets::models::SafetensorsNetwork::load(&p, &spec, &Device::Cpu);
        });
        runs += 1;
    }
    for f in ["qnet.pt", "legacy.pt", "params.pt"] {
        let original = std::fs::read(fx.join("pytorch").join(f)).unwrap();
        for i in 0..MUTANTS {
            if over() {
                break;
            }
            let p = write(&dir, "m.pt", &mutate_bytes(&mut rng, &original));
            survives(&format!("{f} mutant {i}"), || {
                let _ = legible_torch::read_state_dict(&p, None);
            });
            runs += 1;
        }
    }
    eprintln!("{runs} mutants in {:.1?}", start.elapsed());
    assert!(runs >= 500, "only {runs} mutants ran within the time box");
    std::fs::remove_dir_all(&dir).ok();
}
