# Settings of the service (service/settings.py), one SUCTION_GRASP_* variable each.
# Anything left out keeps its documented default. Secrets do not belong here: the
# API keys come from secret.yaml as a file.
apiVersion: v1
kind: ConfigMap
metadata:
  name: suction-grasp
  labels:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
data:
  # Backpressure, sized for the 2 CPUs each pod is given (OPERATIONS.md, "Sizing"):
  # at most one inference per core, a short queue, beyond it an immediate 503 +
  # Retry-After so the robot's client retries on another replica instead of piling up.
  SUCTION_GRASP_MAX_INFLIGHT: "2"
  SUCTION_GRASP_MAX_QUEUE: "4"
  SUCTION_GRASP_REQUEST_TIMEOUT_S: "10"
  SUCTION_GRASP_RETRY_AFTER_S: "1"
  SUCTION_GRASP_MAX_BODY_BYTES: "33554432"
  SUCTION_GRASP_MAX_IMAGE_PIXELS: "16777216"
  # Must stay below the Deployment's terminationGracePeriodSeconds minus its preStop sleep.
  SUCTION_GRASP_GRACEFUL_SHUTDOWN_S: "20"
  # Authentication on for /v1/*; probes and /metrics stay open for the kubelet and Prometheus.
  SUCTION_GRASP_AUTH_ENABLED: "true"
  SUCTION_GRASP_AUTH_HEALTH: "false"
  SUCTION_GRASP_API_KEYS_FILE: /etc/suction-grasp/keys/api-keys
  SUCTION_GRASP_LOG_FORMAT: json
  SUCTION_GRASP_LOG_LEVEL: INFO
  # Pick-outcome feedback: the database URL comes from the Secret; frames of failed
  # picks go to the shared claim of pvc.yaml, at most 2 GiB per replica (10 x 2 GiB
  # fits the 20 Gi claim at hpa.yaml's maxReplicas).
  SUCTION_GRASP_DATA_DIR: /var/lib/suction-grasp
  SUCTION_GRASP_RECORD_FRAMES: failures
  SUCTION_GRASP_FRAMES_MAX_BYTES: "2147483648"
