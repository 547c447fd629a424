//! `legible serve`: load the policy set (or every model of a model
//! repository), bind, serve until SIGTERM / Ctrl-C.

use anyhow::{Context, Result};
use candle_core::Device;
use legible::policy::PolicySet;
use legible::serve::{shutdown_signal, ModelSource, Server, ServerConfig};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    config: ServerConfig,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    let config = args.config;
    config.validate()?;
    let models = match (&config.model_repository, &config.policies) {
        (Some(dir), _) => legible::serve::load_repository(dir, device)?,
        (None, Some(file)) => {
            let set = PolicySet::load(file, device)?;
            vec![ModelSource {
                name: set.name().to_string(),
                version: 1,
                set: Ok(set),
            }]
        }
        (None, None) => anyhow::bail!("give --policies FILE or --model-repository DIR"),
    };
    let one = config.model_repository.is_none();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("legible-http")
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        // (name, policies, actions) of each model that loaded.
        let shapes: Vec<(String, usize, usize)> = models
            .iter()
            .filter_map(|m| Some((m.name.clone(), m.set.as_ref().ok()?)))
            .map(|(n, s)| (n, s.n_policies(), s.n_actions()))
            .collect();
        let server = if one {
            let set = models.into_iter().next().and_then(|m| m.set.ok());
            Server::bind(config.clone(), set.context("the set")?).await?
        } else {
            Server::bind_models(config.clone(), models).await?
        };
        let described: Vec<String> = shapes
            .iter()
            .map(|(n, c, a)| format!("'{n}' ({c} policies, {a} actions)"))
            .collect();
        let label = if described.len() == 1 { "model" } else { "models" };
        // The gRPC address comes before "listening on", which ends the line
        // (scripts and tests read the HTTP address from there).
        let grpc = server
            .grpc_addr()
            .map(|a| format!("grpc on {a}, "))
            .unwrap_or_default();
        eprintln!(
            "legible serve: {label} {}, max_batch {}, max_queue_delay {} us, {grpc}listening on http://{}",
            described.join(", "),
            config.max_batch,
            config.max_queue_delay_us,
            server.local_addr()
        );
        // After the banner: scripts read the address from its first line.
        for (name, version, state) in server.models() {
            if let Err(why) = state {
                eprintln!("legible serve: model '{name}' version {version} is UNAVAILABLE: {why}");
            }
        }
        server.run(shutdown_signal()).await?;
        eprintln!("legible serve: stopped");
        Ok(())
    })
}
