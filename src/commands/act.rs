use std::path::PathBuf;

use anyhow::Result;
use candle_core::{Device, Tensor};
use legible::head::LegibilityOutput;
use legible::policy::{PolicySet, StateCheck};
use legible::{arrays, Error};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// The policy set file, or the policies' model files themselves (ONNX,
    /// safetensors, torch.save, CleanRL, SB3 .zip; several as
    /// `--policies a.zip,b.zip` or repeated), one policy per file named by
    /// its stem, architectures inferred.
    #[arg(long, required = true, num_args = 1.., value_delimiter = ',')]
    policies: Vec<PathBuf>,
    /// The policy the agent pursues (a name from the set).
    #[arg(long)]
    policy: String,
    /// Weight of the legibility term (default: the set file's).
    #[arg(long)]
    alpha: Option<f64>,
    /// States: a .npy array `[N, ...]` of the set's state shape.
    #[arg(long, short)]
    input: PathBuf,
    /// Write the results, by extension: .npy (the legible actions, int64),
    /// or every array (legible and greedy actions, Q-values [N, C, A],
    /// Q_leg, the posteriors for both, and the actor-critic members' values
    /// [N, C], NaN for the others) as .npz, .csv (one row per state) or
    /// .json.
    #[arg(long, short)]
    output: Option<PathBuf>,
    /// Per state: greedy and legible action and the posterior over policies for both.
    #[arg(long, conflicts_with = "json")]
    explain: bool,
    /// One JSON object per state.
    #[arg(long)]
    json: bool,
    /// Sample the action from softmax(Q_leg / TAU) instead of the argmax
    /// (what the paper's authors' code does).
    #[arg(long, value_name = "TAU")]
    sample: Option<f64>,
    /// Seed for --sample.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Act on NaN and infinite states too (refused by default).
    #[arg(long)]
    allow_non_finite: bool,
    /// Convert integer states beyond 2^24 in magnitude to float32, rounding
    /// (refused by default).
    #[arg(long)]
    allow_inexact: bool,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    if let Some(path) = &args.output {
        super::output::Format::of(path)?;
    }
    let mut set = PolicySet::load_models(&args.policies, device)?;
    let check = set.state_check().or(StateCheck {
        allow_non_finite: args.allow_non_finite,
        allow_inexact: args.allow_inexact,
    });
    set.set_state_check(check);
    let pursued_index = set.policy_index(&args.policy)?;
    let states = read_states(&set, &args.input)?;
    let q = set.q_values(&states)?;
    let head = set.head(args.alpha)?;
    let b = q.dims()[0];
    let pursued = vec![pursued_index; b];
    let out = set.legibility(&q, &pursued, &head)?;
    let actions: Vec<u32> = match args.sample {
        Some(tau) => {
            use rand::SeedableRng;
            let mut rng = rand::rngs::StdRng::seed_from_u64(args.seed);
            out.sample_actions(tau, &mut rng)?
        }
        None => out.legible_action.clone(),
    };
    let posterior = Posteriors::of(&out, &actions)?;
    // The value heads' V(s) of actor-critic members, [N, C] (NaN for the others).
    let values = set.values(&states)?;
    if let Some(path) = &args.output {
        write_output(path, &q, values.as_ref(), &out, &actions, &posterior)?;
    }
    let value_rows: Option<Vec<Vec<Option<f32>>>> = values
        .as_ref()
        .map(|v| v.to_vec2::<f32>())
        .transpose()?
        .map(|rows| {
            rows.into_iter()
                .map(|r| r.into_iter().map(|x| x.is_finite().then_some(x)).collect())
                .collect()
        });
    let names = set.policies();
    if args.json {
        let (_, c, a) = q.dims3()?;
        let qs = q.flatten_all()?.to_vec1::<f32>()?;
        for (row, &action) in actions.iter().enumerate() {
            let q_row: Vec<&[f32]> = (0..c).map(|pi| &qs[(row * c + pi) * a..][..a]).collect();
            let mut line = serde_json::json!({
                "state": row,
                "q_values": q_row,
                "greedy_action": out.greedy_action[row],
                "legible_action": action,
                "posterior_greedy": posterior.greedy_row(row),
                "posterior_legible": posterior.legible_row(row),
            });
            if let Some(v) = &value_rows {
                // null for a policy without a value head.
                line["values"] = serde_json::json!(v[row]);
            }
            println!("{line}");
        }
    } else if args.explain {
        println!(
            "set '{}': pursuing '{}' with alpha {} ({} observer); posteriors over [{}]",
            set.name(),
            args.policy,
            head.alpha(),
            observer_name(&set),
            names.join(", ")
        );
        println!(
            "{:>5} {:>7} {:>9}  {:<28} {:>8} {:>9}  {:<28}",
            "state", "greedy", "P(pi_R)", "posterior", "legible", "P(pi_R)", "posterior"
        );
        for (row, &action) in actions.iter().enumerate() {
            let g = posterior.greedy_row(row);
            let l = posterior.legible_row(row);
            println!(
                "{row:>5} {:>7} {:>9.4}  {:<28} {:>8} {:>9.4}  {:<28}",
                out.greedy_action[row],
                g[pursued_index],
                fmt_probs(&g),
                action,
                l[pursued_index],
                fmt_probs(&l)
            );
        }
    } else if args.output.is_none() {
        for a in &actions {
            println!("{a}");
        }
    }
    let changed = actions
        .iter()
        .zip(&out.greedy_action)
        .filter(|(a, g)| a != g)
        .count();
    let mean = |v: Vec<f32>| v.iter().map(|&x| x as f64).sum::<f64>() / v.len().max(1) as f64;
    let (pg, pl) = (
        mean((0..b).map(|r| posterior.greedy_row(r)[pursued_index]).collect()),
        mean((0..b).map(|r| posterior.legible_row(r)[pursued_index]).collect()),
    );
    eprintln!(
        "{b} states: {changed} legible actions differ from the greedy ones; \
         mean P(pi_R = {} | s, a): greedy {pg:.4}, legible {pl:.4}",
        args.policy
    );
    Ok(())
}

fn observer_name(set: &PolicySet) -> String {
    match set.settings().head.observer() {
        legible::head::ObserverModel::Boltzmann { tau } => format!("Boltzmann tau={tau}"),
        legible::head::ObserverModel::EpsilonGreedy { eps } => format!("epsilon-greedy eps={eps}"),
        legible::head::ObserverModel::Greedy => "greedy".to_string(),
    }
}

fn fmt_probs(p: &[f32]) -> String {
    let parts: Vec<String> = p.iter().map(|x| format!("{x:.3}")).collect();
    format!("[{}]", parts.join(" "))
}

/// The states file, converted to the set's dtype under its checks.
pub fn read_states(set: &PolicySet, path: &std::path::Path) -> Result<Tensor, Error> {
    let mut arrays = arrays::read(path)?;
    if arrays.len() != 1 {
        return Err(Error::input(
            "states",
            format!(
                "{} holds {} arrays: give one array of states",
                path.display(),
                arrays.len()
            ),
        ));
    }
    let (_, t) = arrays.remove(0);
    Ok(set.states_from(t, set.state_check())?)
}

/// `P^H(pi | s, a)` over policies, for the greedy and the chosen action.
struct Posteriors {
    c: usize,
    greedy: Vec<f32>,
    legible: Vec<f32>,
}

impl Posteriors {
    fn of(out: &LegibilityOutput, actions: &[u32]) -> Result<Posteriors, Error> {
        let (b, c, a) = out.posterior.dims3().map_err(|e| Error::tensor("posterior", e))?;
        let post = out
            .posterior
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| Error::tensor("posterior", e))?;
        let column = |row: usize, act: u32| (0..c).map(move |pi| (row * c + pi) * a + act as usize);
        let mut greedy = Vec::with_capacity(b * c);
        let mut legible = Vec::with_capacity(b * c);
        for (row, &action) in actions.iter().enumerate().take(b) {
            greedy.extend(column(row, out.greedy_action[row]).map(|i| post[i]));
            legible.extend(column(row, action).map(|i| post[i]));
        }
        Ok(Posteriors { c, greedy, legible })
    }

    fn greedy_row(&self, row: usize) -> Vec<f32> {
        self.greedy[row * self.c..(row + 1) * self.c].to_vec()
    }

    fn legible_row(&self, row: usize) -> Vec<f32> {
        self.legible[row * self.c..(row + 1) * self.c].to_vec()
    }
}

fn write_output(
    path: &std::path::Path,
    q: &Tensor,
    values: Option<&Tensor>,
    out: &LegibilityOutput,
    actions: &[u32],
    post: &Posteriors,
) -> Result<(), Error> {
    let dev = Device::Cpu;
    let ctx = |e| Error::tensor("writing the actions", e);
    let b = actions.len();
    let as_i64 = |v: &[u32]| Tensor::new(v.iter().map(|&x| x as i64).collect::<Vec<_>>().as_slice(), &dev);
    let legible = as_i64(actions).map_err(ctx)?;
    let mut named = vec![
        ("legible_action".to_string(), legible),
        (
            "greedy_action".to_string(),
            as_i64(&out.greedy_action).map_err(ctx)?,
        ),
        ("q_values".to_string(), q.to_device(&dev).map_err(ctx)?),
        ("q_leg".to_string(), out.q_leg.to_device(&dev).map_err(ctx)?),
        (
            "posterior_greedy".to_string(),
            Tensor::from_vec(post.greedy.clone(), (b, post.c), &dev).map_err(ctx)?,
        ),
        (
            "posterior_legible".to_string(),
            Tensor::from_vec(post.legible.clone(), (b, post.c), &dev).map_err(ctx)?,
        ),
    ];
    if let Some(v) = values {
        named.push(("values".to_string(), v.to_device(&dev).map_err(ctx)?));
    }
    super::output::write(path, &named, true)
}
