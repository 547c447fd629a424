//! Generates the KServe v2 gRPC service (messages and the server trait)
//! from `proto/grpc_service.proto` with the vendored protoc.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    // A PROTOC from the environment wins (.cargo/config.toml points it at
    // scripts/protoc, which runs the same vendored binary).
    if std::env::var_os("PROTOC").is_none() {
        std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    }
    println!("cargo:rerun-if-changed=proto/grpc_service.proto");
    tonic_prost_build::configure()
        .build_client(false)
        .build_transport(false)
        .compile_protos(&["proto/grpc_service.proto"], &["proto"])?;
    Ok(())
}
