# legible serve in a small image: build with the Rust toolchain, run on
# Debian slim as a non-root user. The build context is the repository root:
#   docker build -t legible .
#   docker run -p 8080:8080 -p 8081:8081 legible
# (serves the shipped CartPole set; mount a model repository over /models
# and set LEGIBLE_POLICIES to serve another set.)

# --- build -----------------------------------------------------------------
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
# protoc comes from the protoc-bin-vendored crate (scripts/protoc), so the
# image needs no system protoc. Only the binary is built.
RUN cargo build --release --locked --bin legible \
 && strip target/release/legible

# --- run -------------------------------------------------------------------
FROM debian:bookworm-slim AS runtime
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin legible
COPY --from=build /src/target/release/legible /usr/local/bin/legible
COPY --from=build /src/models /models
USER 10001
ENV LEGIBLE_POLICIES=/models/cartpole-targets/set.toml \
    LEGIBLE_ADDR=0.0.0.0:8080 \
    LEGIBLE_GRPC_ADDR=0.0.0.0:8081
EXPOSE 8080 8081
# SIGTERM: stop accepting, finish what is in flight, exit 0.
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/legible", "serve"]
