# Recorded depth frames of every replica (SUCTION_GRASP_RECORD_FRAMES), mounted at
# SUCTION_GRASP_DATA_DIR. The replicas share it, so it must be ReadWriteMany (NFS,
# CephFS, EFS, Filestore, Azure Files, ...). Each replica keeps what it wrote and what
# it found at start under SUCTION_GRASP_FRAMES_MAX_BYTES: size the claim at that cap
# times maxReplicas of hpa.yaml, or point SUCTION_GRASP_RECORD_FRAMES to "off" where no
# shared storage exists (answers and feedback live in PostgreSQL either way).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: suction-grasp-data
  labels:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 20Gi
