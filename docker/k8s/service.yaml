apiVersion: v1
kind: Service
metadata:
  name: suction-grasp
  labels:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
