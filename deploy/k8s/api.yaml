# API replicas (fleet mode): they store jobs and send them to RabbitMQ, animate, and serve downloads; they never run
# an enrolment (the workers do). Replicas keep no local state that matters: metadata in PostgreSQL, files on the
# shared volume (or S3).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: imitator-api
  labels:
    app.kubernetes.io/name: imitator
    app.kubernetes.io/component: api
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: imitator
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        app.kubernetes.io/name: imitator
        app.kubernetes.io/component: api
    spec:
      # requests in flight finish (uvicorn's graceful shutdown); docker-compose.yml gives the API 20 s too
      terminationGracePeriodSeconds: 30
      securityContext:
        # the image's user (Dockerfile: USER 10001:10001); fsGroup so that user can write the volume
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: api
          image: imitator:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["imitator", "serve"]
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
            # the same on every replica, or they would map one API key to different owners
            - name: IMITATOR_OWNER_SECRET
              valueFrom:
                secretKeyRef: {name: imitator-secrets, key: IMITATOR_OWNER_SECRET}
            # required: the API binds 0.0.0.0 and refuses a non-loopback bind without keys
            - name: IMITATOR_API_KEYS
              valueFrom:
                secretKeyRef: {name: imitator-secrets, key: IMITATOR_API_KEYS}
          ports:
            - name: http
              containerPort: 8000
          # /healthz: the process answers; restart it only when it does not
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            initialDelaySeconds: 10
            periodSeconds: 15
            timeoutSeconds: 5
            failureThreshold: 4
          # /readyz: the model is loaded and storage is writable (503 otherwise): out of the Service until it is
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            initialDelaySeconds: 5
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              memory: 3Gi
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
