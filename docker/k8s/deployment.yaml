apiVersion: apps/v1
kind: Deployment
metadata:
  name: suction-grasp
  labels:
    app.kubernetes.io/name: suction-grasp
    app.kubernetes.io/component: grasp-service
spec:
  # No `replicas`: the HorizontalPodAutoscaler (hpa.yaml, minReplicas 2) owns the
  # count, and a replica count here would reset it on every `kubectl apply`.
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: suction-grasp
      app.kubernetes.io/component: grasp-service
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never fewer ready replicas than asked for during a rollout.
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: suction-grasp
        app.kubernetes.io/component: grasp-service
      annotations:
        # For Prometheus' kubernetes-pods service discovery; /metrics stays open
        # unless SUCTION_GRASP_AUTH_HEALTH is true.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # Longer than the preStop sleep plus SUCTION_GRASP_GRACEFUL_SHUTDOWN_S, so the
      # kubelet never kills a pod that is still finishing requests.
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Lets the non-root user read the mounted API-key file and write the data volume.
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: suction-grasp
              app.kubernetes.io/component: grasp-service
      containers:
        - name: suction-grasp
          image: suction-grasp:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve", "--host", "0.0.0.0", "--port", "8000"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          envFrom:
            - configMapRef:
                name: suction-grasp
          # Native thread pools (OpenMP, OpenBLAS) size themselves from the node's core
          # count, not from the pod's CPU limit: on a large node they would start dozens
          # of threads and the CFS quota would throttle every inference. Cap them at
          # the limit.
          env:
            # Every replica records into one PostgreSQL database; its URL (with the
            # password) is a Secret, not ConfigMap, value.
            - name: SUCTION_GRASP_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: suction-grasp-api-keys
                  key: database-url
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
            - name: OPENBLAS_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  resource: limits.cpu
          resources:
            # Requests equal limits: Guaranteed QoS, so inference latency does not
            # depend on what the neighbours on the node do.
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 2Gi
          # The model is loaded and verified during start-up; give it time before
          # liveness counts.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
            timeoutSeconds: 2
          # Out of the Service's endpoints while no model can answer.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          # Restart only a process that stopped answering at all: a saturated pod
          # still answers /healthz (it is never queued behind inferences).
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Keep serving while the endpoint removal reaches every kube-proxy and
            # ingress, then SIGTERM lets uvicorn drain in-flight requests.
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
            - name: api-keys
              mountPath: /etc/suction-grasp/keys
              readOnly: true
            # Recorded depth frames (SUCTION_GRASP_DATA_DIR in configmap.yaml).
            - name: data
              mountPath: /var/lib/suction-grasp
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
        - name: api-keys
          secret:
            secretName: suction-grasp-api-keys
            defaultMode: 0440
            # Only the key file: the database URL reaches the process as a variable.
            items:
              - key: api-keys
                path: api-keys
        - name: data
          persistentVolumeClaim:
            claimName: suction-grasp-data
