# The service and a Prometheus scraping it, on one machine:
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
      # Off for a lab bench. To require keys, set SUCTION_GRASP_AUTH_ENABLED to
      # "true" and SUCTION_GRASP_API_KEYS to a comma-separated list (>= 16 chars each).
      SUCTION_GRASP_AUTH_ENABLED: "false"
      # Native thread pools size themselves from the host's cores, not from `cpus`.
      OMP_NUM_THREADS: "2"
      OPENBLAS_NUM_THREADS: "2"
    read_only: true
    tmpfs:
      - /tmp
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    # Matches SUCTION_GRASP_GRACEFUL_SHUTDOWN_S (default 30 s) plus a margin.
    stop_grace_period: 35s
    cpus: 2
    mem_limit: 2g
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
