# Enrolment workers (`imitator worker`): consume the RabbitMQ queue and run each job (torch) in a child process.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: imitator-worker
  labels:
    app.kubernetes.io/name: imitator
    app.kubernetes.io/component: worker
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: imitator
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        app.kubernetes.io/name: imitator
        app.kubernetes.io/component: worker
    spec:
      # SIGTERM: the worker stops its child (5 s, then SIGKILL and 5 s more), hands the job back (queued again for
      # another worker) and waits up to 30 s for its consumer threads: 40 s at most (service/fleet_worker.py; the
      # compose file's stop_grace_period). 60 s leaves room, so the kubelet's SIGKILL does not cut the hand-back
      # short (if it did, the job's lease would lapse and it would be retried anyway, as attempt + 1).
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: worker
          image: imitator:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["imitator", "worker"]
          envFrom:
            - configMapRef:
                name: imitator-config
          env:
            - name: IMITATOR_DATABASE_URL
              valueFrom:
                secretKeyRef: {name: imitator-secrets, key: IMITATOR_DATABASE_URL}
            - name: IMITATOR_QUEUE_URL
              valueFrom:
                secretKeyRef: {name: imitator-secrets, key: IMITATOR_QUEUE_URL}
          # No HTTP port: the worker touches /tmp/imitator-worker.alive on every reaper tick (every few seconds) while
          # it consumes; stale for over a minute means it is wedged, and the kubelet restarts it.
          livenessProbe:
            exec:
              command: ["python", "-c", "import os, sys, time; sys.exit(time.time() - os.path.getmtime('/tmp/imitator-worker.alive') > 60)"]
            initialDelaySeconds: 30
            periodSeconds: 30
            timeoutSeconds: 10
            failureThreshold: 3
          resources:
            # one adaptation at a time (IMITATOR_WORKERS=1): torch on CPU
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /data
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: imitator-data
