//! `legible serve`: load the policy set, bind, serve until SIGTERM / Ctrl-C.

use anyhow::{Context, Result};
use candle_core::Device;
use legible::policy::PolicySet;
use legible::server::{shutdown_signal, Server, ServerConfig};

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    config: ServerConfig,
}

pub fn run(args: Args, device: &Device) -> Result<()> {
    let config = args.config;
    config.validate()?;
    let set = PolicySet::load(&config.policies, device)?;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("legible-http")
        .build()
        .context("starting the async runtime")?;
    runtime.block_on(async move {
        let (name, c, a) = (set.name().to_string(), set.n_policies(), set.n_actions());
        let server = Server::bind(config.clone(), set).await?;
        // The gRPC address comes before "listening on", which ends the line
        // (scripts and tests read the HTTP address from there).
        let grpc = server
            .grpc_addr()
            .map(|a| format!("grpc on {a}, "))
            .unwrap_or_default();
        eprintln!(
            "legible serve: model '{name}' ({c} policies, {a} actions), max_batch {}, max_queue_delay {} us, {grpc}listening on http://{}",
            config.max_batch,
            config.max_queue_delay_us,
            server.local_addr()
        );
        server.run(shutdown_signal()).await?;
        eprintln!("legible serve: stopped");
        Ok(())
    })
}
