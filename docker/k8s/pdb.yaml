# Node drains and cluster upgrades keep at least one replica answering.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: suction-grasp
  labels:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: suction-grasp
      app.kubernetes.io/component: grasp-service
