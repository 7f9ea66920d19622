# Two coordinator replicas on one PostgreSQL database, and two workers on each, on one host
# (the layout of README "Scaling out"; docker-compose.yml is the one-file SQLite coordinator).
# The token and the database password come from the environment:
#
#   export OPESEL_TOKEN=$(openssl rand -hex 32) OPESEL_DB_PASSWORD=$(openssl rand -hex 16)
#   docker compose -f docker-compose.postgres.yml up -d --build
#   opesel study submit --preset sepsis-demo --watch    # from the host, same OPESEL_TOKEN
#
# Replica A listens on 127.0.0.1:8080 and replica B on 127.0.0.1:8081 of the host; either
# serves every study (put a load balancer in front of both to survive the loss of one). The
# database lives in the `opesel-pg` volume; each replica applies the schema at start (at once
# is safe). Every command line below is checked against the CLI's parser by the test suite.

x-coordinator: &coordinator
  image: opesel:latest
  command: ["server", "--listen", "0.0.0.0:8080"]
  environment:
    # Comma-separated: several tokens are accepted at once, for rotation.
    OPESEL_TOKENS: ${OPESEL_TOKEN:?set OPESEL_TOKEN to a shared secret}
    # The database from the environment, so its password is not on the command line.
    OPESEL_DB: postgres://opesel:${OPESEL_DB_PASSWORD:?set OPESEL_DB_PASSWORD}@postgres:5432/opesel
  depends_on:
    postgres:
      condition: service_healthy
  restart: unless-stopped
  stop_grace_period: 30s

x-worker: &worker
  image: opesel:latest
  environment:
    OPESEL_TOKEN: ${OPESEL_TOKEN:?set OPESEL_TOKEN to a shared secret}
  restart: unless-stopped
  # SIGTERM lets running jobs finish (or be released) within the grace period.
  stop_grace_period: 40s

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: opesel
      POSTGRES_DB: opesel
      POSTGRES_PASSWORD: ${OPESEL_DB_PASSWORD:?set OPESEL_DB_PASSWORD}
    volumes:
      - opesel-pg:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "opesel", "-d", "opesel"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped
    stop_grace_period: 30s

  coordinator-a:
    <<: *coordinator
    build: .
    ports:
      - "127.0.0.1:8080:8080"

  coordinator-b:
    <<: *coordinator
    ports:
      - "127.0.0.1:8081:8080"

  worker-a1:
    <<: *worker
    command: ["worker", "--coordinator", "http://coordinator-a:8080", "--cache-dir", "/cache", "--worker-id", "worker-a1", "--grace-seconds", "30"]
    depends_on:
      - coordinator-a
    volumes:
      - worker-a1-cache:/cache

  worker-a2:
    <<: *worker
    command: ["worker", "--coordinator", "http://coordinator-a:8080", "--cache-dir", "/cache", "--worker-id", "worker-a2", "--grace-seconds", "30"]
    depends_on:
      - coordinator-a
    volumes:
      - worker-a2-cache:/cache

  worker-b1:
    <<: *worker
    command: ["worker", "--coordinator", "http://coordinator-b:8080", "--cache-dir", "/cache", "--worker-id", "worker-b1", "--grace-seconds", "30"]
    depends_on:
      - coordinator-b
    volumes:
      - worker-b1-cache:/cache

  worker-b2:
    <<: *worker
    command: ["worker", "--coordinator", "http://coordinator-b:8080", "--cache-dir", "/cache", "--worker-id", "worker-b2", "--grace-seconds", "30"]
    depends_on:
      - coordinator-b
    volumes:
      - worker-b2-cache:/cache

volumes:
  opesel-pg:
  worker-a1-cache:
  worker-a2-cache:
  worker-b1-cache:
  worker-b2-cache:
