# GANPlan planner: stateless replicas; planning is CPU-bound (one worker process per core).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ganplan
  labels: { app.kubernetes.io/name: ganplan, app.kubernetes.io/component: planner }
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels: { app.kubernetes.io/name: ganplan }
  strategy:
    type: RollingUpdate
    rollingUpdate: { maxSurge: 1, maxUnavailable: 0 }   # a new model is ready before an old pod leaves
  template:
    metadata:
      labels: { app.kubernetes.io/name: ganplan, app.kubernetes.io/component: planner }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      terminationGracePeriodSeconds: 30                 # >= request_timeout + body_timeout + 1 (26 s by default): SIGTERM drains
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: ganplan
          image: ganplan:0.1.0                          # set to your registry's tag (kustomize images:)
          imagePullPolicy: IfNotPresent
          ports:
            - { name: http, containerPort: 8000 }
          env:
            - { name: GANPLAN_HOST, value: "0.0.0.0" }
            - { name: GANPLAN_PORT, value: "8000" }
            - { name: GANPLAN_LOG_LEVEL, value: info }
            - name: GANPLAN_WORKERS                     # one planning process per CPU of the limit
              valueFrom:
                resourceFieldRef: { resource: limits.cpu, divisor: "1" }
            - name: GANPLAN_CHECK_THREADS               # a lone plan's collision tests on every CPU of the limit
              valueFrom:                                # (the node's core count would oversubscribe the quota)
                resourceFieldRef: { resource: limits.cpu, divisor: "1" }
            - name: NUMBA_NUM_THREADS                   # numba's thread pool: the limit, not the node's cores
              valueFrom:
                resourceFieldRef: { resource: limits.cpu, divisor: "1" }
            - name: GANPLAN_TOKEN                       # auth on when the Secret exists
              valueFrom:
                secretKeyRef: { name: ganplan-token, key: token, optional: true }
            - { name: GANPLAN_CAMERA, value: /etc/ganplan/camera.json }   # the installed camera (camera.yaml)
          resources:
            requests: { cpu: "2", memory: 2Gi }               # ~0.75 GB a planning worker after warm-up
            limits: { cpu: "2", memory: 3Gi }
          startupProbe:                                 # model load + warm-up
            httpGet: { path: /readyz, port: http }
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:                               # out of the Service while not ready / overloaded
            httpGet: { path: /readyz, port: http }
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:                                # restart only a dead process
            exec:                                       # as the image's HEALTHCHECK (deploy/probe.py): podman
              command: [ganplan-probe, /healthz]        # kube play runs this, not an httpGet (curl, named port)
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: [ALL] }
          volumeMounts:
            - { name: tmp, mountPath: /tmp }
            - { name: camera, mountPath: /etc/ganplan, readOnly: true }
      volumes:
        - name: tmp
          emptyDir: { medium: Memory, sizeLimit: 64Mi }
        - name: camera                                  # not optional: without it the pod does not start
          configMap: { name: ganplan-camera }
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: { app.kubernetes.io/name: ganplan }
