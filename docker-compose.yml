# A coordinator and two workers on one host. The token comes from the environment:
#
#   export OPESEL_TOKEN=$(openssl rand -hex 32)
#   docker compose up -d --build
#   opesel study submit --preset sepsis-demo --watch    # from the host, same OPESEL_TOKEN
#
# The coordinator's database lives in the `opesel-db` volume and survives restarts; each
# worker keeps its artifact cache (and results awaiting acknowledgement) in its own volume.
# Every command line below is checked against the CLI's parser by the test suite.

x-worker: &worker
  image: opesel:latest
  environment:
    OPESEL_TOKEN: ${OPESEL_TOKEN:?set OPESEL_TOKEN to a shared secret}
  depends_on:
    - coordinator
  restart: unless-stopped
  # SIGTERM lets running jobs finish (or be released) within the grace period.
  stop_grace_period: 40s

services:
  coordinator:
    build: .
    image: opesel:latest
    command: ["server", "--db", "/data/opesel.db", "--listen", "0.0.0.0:8080"]
    environment:
      # Comma-separated: several tokens are accepted at once, for rotation.
      OPESEL_TOKENS: ${OPESEL_TOKEN:?set OPESEL_TOKEN to a shared secret}
    ports:
      - "127.0.0.1:8080:8080"
    volumes:
      - opesel-db:/data
    restart: unless-stopped
    stop_grace_period: 30s

  worker-1:
    <<: *worker
    command: ["worker", "--coordinator", "http://coordinator:8080", "--cache-dir", "/cache", "--worker-id", "worker-1", "--grace-seconds", "30"]
    volumes:
      - worker-1-cache:/cache

  worker-2:
    <<: *worker
    command: ["worker", "--coordinator", "http://coordinator:8080", "--cache-dir", "/cache", "--worker-id", "worker-2", "--grace-seconds", "30"]
    volumes:
      - worker-2-cache:/cache

volumes:
  opesel-db:
  worker-1-cache:
  worker-2-cache:
