# API keys, one per line ('#' starts a comment), mounted as a file and named by
# SUCTION_GRASP_API_KEYS_FILE in configmap.yaml; and the URL of the PostgreSQL database
# that every replica records answers and pick outcomes in, given to the container as
# SUCTION_GRASP_DATABASE_URL (deployment.yaml).
#
# THE VALUES BELOW ARE PLACEHOLDERS. It is public (it is in this repository) and must
# be replaced before deploying, e.g.:
#   kubectl create secret generic suction-grasp-api-keys \
#     --from-literal=api-keys="$(openssl rand -hex 32)" --dry-run=client -o yaml \
#     | kubectl apply -f -
# Keys must be at least 16 characters; several keys (one per line) allow rotation.
# The database URL: postgresql+psycopg://USER:PASSWORD@HOST:5432/DB (a managed
# PostgreSQL, or one run in the cluster); add it with --from-literal=database-url=...
apiVersion: v1
kind: Secret
metadata:
  name: suction-grasp-api-keys
  labels:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
type: Opaque
stringData:
  api-keys: |
    # placeholder, replace before deploying
    REPLACE-ME-placeholder-api-key-0000
  database-url: postgresql+psycopg://suction:REPLACE-ME@postgres:5432/suction
