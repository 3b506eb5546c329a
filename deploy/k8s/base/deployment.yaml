apiVersion: apps/v1
kind: Deployment
metadata:
  name: drivepi
  labels:
    app.kubernetes.io/name: drivepi
spec:
  # No `replicas`: the HorizontalPodAutoscaler owns the count (an applied value would fight it).
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: drivepi
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: drivepi
    spec:
      # preStop sleep (10) + DRIVEPI_DRAIN_TIMEOUT_S (60, = DRIVEPI_REQUEST_TIMEOUT_S, the longest a
      # request may run) + 10 s for uvicorn and the engine worker to stop.
      terminationGracePeriodSeconds: 80
      # Service links would inject DRIVEPI_PORT=tcp://… (from the Service named drivepi) into the
      # settings' own DRIVEPI_ namespace.
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: drivepi
      containers:
        - name: drivepi
          image: drivepi-serve
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          envFrom:
            - configMapRef:
                name: drivepi-settings
          env:
            - name: DRIVEPI_API_KEY
              valueFrom:
                secretKeyRef:
                  name: drivepi-api-key
                  key: DRIVEPI_API_KEY
            # torch would size its thread pool to the node's cores, not to this container's CPUs.
            - name: OMP_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: drivepi
                  resource: limits.cpu
                  divisor: "1"
          resources:
            # Memory: ~0.6 GiB process (bench/sizing.py, tiny) + the 1 GiB scene cache bound + prefill
            # batches and decode KV. requests = limits: Guaranteed QoS, whole CPUs for torch.
            requests:
              cpu: "2"
              memory: 3Gi
            limits:
              cpu: "2"
              memory: 3Gi
          # /readyz turns 200 once the model is loaded and warmed; until then liveness is not checked,
          # so a slow load is not mistaken for a hang. 60 × 5 s = 5 minutes to load.
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 60
          # 503 only when the engine worker died: restart the container.
          livenessProbe:
            httpGet:
              path: /livez
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          # 503 while loading, warming or draining: take the pod out of the Service's endpoints.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          lifecycle:
            # SIGTERM comes after this: meanwhile the pod keeps serving while endpoint controllers and
            # ingress-nginx drop it, so no new request is sent to a draining replica.
            preStop:
              exec:
                command: ["sleep", "10"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
