# cmappo: one image with both binaries, `learner` and `actor`.
#
#   docker build -f deploy/Dockerfile -t cmappo:latest .
#
# Stages: `build` compiles the release binaries in the official Rust image;
# the final stage is a slim Debian with the two binaries, run as an
# unprivileged user, with a HEALTHCHECK on the learner's gRPC health
# service. The `runtime-local` target packs binaries built elsewhere (put
# `learner` and `actor` in deploy/bin/) for machines without a registry;
# the cluster test uses it.

ARG RUST_IMAGE=rust:1.95-slim-bookworm
ARG BASE_IMAGE=debian:bookworm-slim

FROM ${BASE_IMAGE} AS runtime-base
# No useradd needed: the account is two lines, so any Debian-like base works.
RUN echo 'cmappo:x:10001:10001:cmappo:/data:/usr/sbin/nologin' >> /etc/passwd \
 && echo 'cmappo:x:10001:' >> /etc/group \
 && mkdir -p /data \
 && chown 10001:10001 /data
WORKDIR /data
ENV RUST_LOG=info
# 50051: gRPC (actors, health); 9100: Prometheus /metrics (with --metrics).
EXPOSE 50051 9100
# Only meaningful for the learner; actors override it (compose, k8s).
HEALTHCHECK --interval=10s --timeout=5s --start-period=30s --retries=3 \
  CMD ["learner", "health", "--connect", "http://127.0.0.1:50051"]
USER 10001:10001
CMD ["learner", "--help"]

FROM runtime-base AS runtime-local
COPY deploy/bin/ /usr/local/bin/

FROM ${RUST_IMAGE} AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin learner --bin actor \
 && mkdir -p /out \
 && cp target/release/learner target/release/actor /out/

FROM runtime-base AS runtime
COPY --from=build /out/ /usr/local/bin/
