# Courtside on PostgreSQL: the server (migrations at start, readiness on /readyz), workers, and a simulated robot.
# Configure in .env beside this file (docs/deployment.md):
#   POSTGRES_PASSWORD=...        COURTSIDE_SECRET_KEY=...  (>= 32 characters)
#   COURTSIDE_ROBOT_TOKEN=...    (courtside-server robots token <name>, once the server runs)
# Scale: docker-compose up -d --scale worker=3 --scale agent=2
#
# Every COURTSIDE_* variable the server's settings read (server/settings.py) is set once, below, and shared by the
# server and the workers, so both always run with the same configuration (tests/e2e/test_compose.py checks it).

x-courtside-image: &courtside-image
  build:
    context: .
    dockerfile: Dockerfile
  image: courtside:0.1.0

x-courtside-settings: &courtside-settings
  COURTSIDE_DATA_DIR: /var/lib/courtside
  COURTSIDE_DATABASE_URL: postgresql+psycopg://courtside:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@db:5432/courtside
  COURTSIDE_SECRET_KEY: ${COURTSIDE_SECRET_KEY:?set COURTSIDE_SECRET_KEY (32+ characters) in .env}
  COURTSIDE_DEMO: "false"
  COURTSIDE_MAX_UPLOAD_BYTES: ${COURTSIDE_MAX_UPLOAD_BYTES:-67108864}
  COURTSIDE_EVALUATORS_PER_STROKE: ${COURTSIDE_EVALUATORS_PER_STROKE:-1}
  COURTSIDE_RESERVATION_SECONDS: ${COURTSIDE_RESERVATION_SECONDS:-300}
  COURTSIDE_AUTO_PUBLISH: ${COURTSIDE_AUTO_PUBLISH:-false}
  COURTSIDE_WORKER_LEASE_SECONDS: ${COURTSIDE_WORKER_LEASE_SECONDS:-60}
  COURTSIDE_WORKER_HEARTBEAT_SECONDS: ${COURTSIDE_WORKER_HEARTBEAT_SECONDS:-10}
  COURTSIDE_WORKER_POLL_SECONDS: ${COURTSIDE_WORKER_POLL_SECONDS:-1}
  COURTSIDE_JOB_MAX_ATTEMPTS: ${COURTSIDE_JOB_MAX_ATTEMPTS:-3}
  # Jobs run in the worker service, which scales on its own; the server process only serves.
  COURTSIDE_EMBEDDED_WORKER: "false"
  COURTSIDE_LONG_POLL_MAX_SECONDS: ${COURTSIDE_LONG_POLL_MAX_SECONDS:-60}
  COURTSIDE_LOGIN_TOKEN_HOURS: ${COURTSIDE_LOGIN_TOKEN_HOURS:-12}
  COURTSIDE_STATS_BOOTSTRAP_SAMPLES: ${COURTSIDE_STATS_BOOTSTRAP_SAMPLES:-2000}
  COURTSIDE_STATS_CONFIDENCE: ${COURTSIDE_STATS_CONFIDENCE:-0.95}
  # Addresses or networks of reverse proxies whose X-Forwarded-For is believed (none: the TCP peer is the client).
  COURTSIDE_TRUSTED_PROXIES: ${COURTSIDE_TRUSTED_PROXIES:-}
  COURTSIDE_LOG_LEVEL: ${COURTSIDE_LOG_LEVEL:-INFO}
  COURTSIDE_LOG_FORMAT: json

services:
  db:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: courtside
      POSTGRES_DB: courtside
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - db-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U courtside -d courtside"]
      interval: 5s
      timeout: 5s
      retries: 10
    restart: unless-stopped

  server:
    <<: *courtside-image
    command: ["courtside-server", "serve", "--host", "0.0.0.0", "--port", "8000", "--migrate"]
    environment:
      <<: *courtside-settings
    volumes:
      - data:/var/lib/courtside
    ports:
      - "${COURTSIDE_PORT:-8000}:8000"
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"
      interval: 10s
      timeout: 5s
      retries: 6
      start_period: 30s
    # A robot's long poll is held for up to LONG_POLL_MAX_SECONDS; give requests in flight time to finish.
    stop_grace_period: 70s
    restart: unless-stopped

  worker:
    <<: *courtside-image
    command: ["courtside-server", "worker"]
    environment:
      <<: *courtside-settings
    volumes:
      - data:/var/lib/courtside
    depends_on:
      server:
        condition: service_healthy
    # A stopped worker finishes its job's step and releases it; a killed one's lease expires and another reruns it.
    stop_grace_period: 60s
    restart: unless-stopped

  agent:
    <<: *courtside-image
    command:
      - courtside-agent
      - run
      - --server
      - http://server:8000
      - --spool-pool
      - /var/lib/courtside-agent
      - --explore
      - --interval
      - "1"
    environment:
      COURTSIDE_AGENT_TOKEN: ${COURTSIDE_ROBOT_TOKEN:-}
      OPENBLAS_NUM_THREADS: "1"
    volumes:
      - agent-spool:/var/lib/courtside-agent
    depends_on:
      server:
        condition: service_healthy
    stop_grace_period: 30s
    restart: unless-stopped

volumes:
  db-data:
  data:
  agent-spool:
