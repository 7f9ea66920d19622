# opesel: one image for the coordinator and the workers (the command picks the role).
#
#   docker build -t opesel .
#   docker run --rm opesel --help
#
# Build stage: the release binary from the locked dependency set.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin opesel \
 && strip target/release/opesel

# Runtime stage: a slim Debian with the binary, run as an unprivileged user. TLS is rustls,
# so no OpenSSL is needed; ca-certificates lets workers reach an https coordinator.
FROM debian:bookworm-slim
RUN apt-get update \
 && apt-get install -y --no-install-recommends ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --system --uid 10001 --user-group --home-dir /var/lib/opesel --create-home opesel \
 && mkdir -p /data /cache \
 && chown opesel:opesel /data /cache
COPY --from=build /src/target/release/opesel /usr/local/bin/opesel
USER opesel
WORKDIR /var/lib/opesel
# /data holds the coordinator's SQLite file (with its WAL); /cache a worker's artifact cache.
VOLUME ["/data", "/cache"]
EXPOSE 8080
ENTRYPOINT ["opesel"]
CMD ["--help"]
