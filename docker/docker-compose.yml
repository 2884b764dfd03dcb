# The service, the PostgreSQL database of its recorded answers and pick outcomes, and
# a Prometheus scraping it, on one machine:
#   docker compose -f docker/docker-compose.yml up --build
# Grasp API on http://127.0.0.1:8000, Prometheus on http://127.0.0.1:9090.
# Both ports are published on loopback only; change the host part to expose them.
name: suction-grasp

services:
  suction-grasp:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: suction-grasp:0.1.0
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    ports:
      - "127.0.0.1:8000:8000"
    environment:
      SUCTION_GRASP_MAX_INFLIGHT: "2"
      SUCTION_GRASP_MAX_QUEUE: "4"
      SUCTION_GRASP_LOG_FORMAT: json
      # Answers and feedback in the postgres service below (change the password there
      # and here together); recorded frames in the suction-grasp-data volume.
      SUCTION_GRASP_DATABASE_URL: postgresql+psycopg://suction:change-me@postgres:5432/suction
      SUCTION_GRASP_DATA_DIR: /var/lib/suction-grasp
      SUCTION_GRASP_RECORD_FRAMES: failures
      SUCTION_GRASP_FRAMES_MAX_BYTES: "2147483648"
      # Off for a lab bench. To require keys, set SUCTION_GRASP_AUTH_ENABLED to
      # "true" and SUCTION_GRASP_API_KEYS to a comma-separated list (>= 16 chars each).
      SUCTION_GRASP_AUTH_ENABLED: "false"
      # Native thread pools size themselves from the host's cores, not from `cpus`.
      OMP_NUM_THREADS: "2"
      OPENBLAS_NUM_THREADS: "2"
    read_only: true
    tmpfs:
      - /tmp
    volumes:
      - suction-grasp-data:/var/lib/suction-grasp
    depends_on:
      postgres:
        condition: service_healthy
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    # Matches SUCTION_GRASP_GRACEFUL_SHUTDOWN_S (default 30 s) plus a margin.
    stop_grace_period: 35s
    cpus: 2
    mem_limit: 2g
    restart: unless-stopped

  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: suction
      POSTGRES_PASSWORD: change-me
      POSTGRES_DB: suction
    volumes:
      - postgres-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "suction", "-d", "suction"]
      interval: 5s
      timeout: 3s
      retries: 10
    # Not published: only the service talks to it, over the compose network.
    stop_grace_period: 30s
    restart: unless-stopped

  prometheus:
    image: prom/prometheus:v2.53.0
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
    volumes:
      - ./prometheus.yml:/etc/prometheus/prometheus.yml:ro
      - ./prometheus-rules.yml:/etc/prometheus/prometheus-rules.yml:ro
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      suction-grasp:
        condition: service_healthy
    restart: unless-stopped

volumes:
  prometheus-data:
  postgres-data:
  suction-grasp-data:
