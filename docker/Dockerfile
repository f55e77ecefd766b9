# syntax=docker/dockerfile:1
#
# torqued: one image for `torqued serve` (the controller service) and `torqued edge run` (the
# agent next to the arm). Multi-stage: dependencies are cooked in their own layer (cargo-chef),
# so a source change rebuilds only torqued; the runtime is distroless (glibc, no shell),
# non-root, with the one binary.
#
#   docker build -f docker/Dockerfile -t torqued .          # from the repository root
#
# NOT BUILT where it was written (that machine has no Docker engine): it is linted with hadolint
# in CI, and docker/compose.yaml is validated with `docker-compose config`. See docs/operations.md.

ARG RUST_VERSION=1.95

FROM rust:${RUST_VERSION}-slim-bookworm AS chef
RUN cargo install cargo-chef --locked --version 0.1.78
WORKDIR /src

FROM chef AS planner
COPY . .
RUN cargo chef prepare --recipe-path recipe.json

FROM chef AS builder
COPY --from=planner /src/recipe.json recipe.json
# Dependencies only: this layer is reused until Cargo.toml or Cargo.lock change.
RUN cargo chef cook --release --locked --recipe-path recipe.json
COPY . .
RUN cargo build --release --locked --bin torqued \
    && mkdir -p /out/data /out/run \
    && cp target/release/torqued /out/torqued

FROM gcr.io/distroless/cc-debian12:nonroot AS runtime
COPY --from=builder /out/torqued /usr/local/bin/torqued
# The data directory (the experiment store: SQLite + series files), owned by nonroot.
COPY --from=builder --chown=65532:65532 /out/data /var/lib/torqued
# Where the server's Unix socket lives (compose shares it with the agent in a volume).
COPY --from=builder --chown=65532:65532 /out/run /run/torqued
# Defaults for a first start; compose mounts the real ones over them (docker/config/).
COPY docker/config/ /etc/torqued/
USER 65532:65532
VOLUME ["/var/lib/torqued"]
# 50051 gRPC, 9090 the server's metrics, 9310 the agent's operator endpoint.
EXPOSE 50051 9090 9310
# The server's own health check (grpc.health.v1); compose overrides it for the agent.
HEALTHCHECK --interval=10s --timeout=6s --start-period=10s --retries=3 \
    CMD ["/usr/local/bin/torqued", "health", "--url", "http://127.0.0.1:50051"]
ENTRYPOINT ["/usr/local/bin/torqued"]
CMD ["serve", "--config", "/etc/torqued/torqued.toml"]
