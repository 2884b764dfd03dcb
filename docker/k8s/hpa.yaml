# Scales on CPU: inference is CPU-bound, so a pod's CPU use tracks its load closely,
# and the metric needs nothing beyond metrics-server. 70 % of the 2-CPU request
# leaves head-room for a burst while new pods start (they need ~30 s to load the model).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: suction-grasp
  labels:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: suction-grasp
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 30
    scaleDown:
      # A pick cell's load comes in shifts; do not drop pods on a short lull.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
