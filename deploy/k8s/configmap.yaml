# Non-secret settings for the API and the workers (both Deployments: envFrom). Secrets (database and broker URLs,
# the owner secret, the API keys) come from the Secret `imitator-secrets` (examples/secret.yaml).
apiVersion: v1
kind: ConfigMap
metadata:
  name: imitator-config
  labels:
    app.kubernetes.io/name: imitator
data:
  IMITATOR_HOST: "0.0.0.0"
  IMITATOR_PORT: "8000"
  # the ReadWriteMany volume (pvc.yaml), mounted here in every pod: job inputs, profile versions, animations,
  # worker logs (with IMITATOR_BLOB_URL set, only the logs and a local cache live here)
  IMITATOR_DATA_DIR: /data
  IMITATOR_JOB_TIMEOUT_S: "3600"
  IMITATOR_LEASE_S: "30"
  IMITATOR_LOG_LEVEL: info
  IMITATOR_THREADS: "1"
  IMITATOR_MAX_CONCURRENT_ANIMATIONS: "1"
  # jobs one worker pod runs at once (its resources in worker.yaml are sized for one)
  IMITATOR_WORKERS: "1"
  # Blobs on an S3-compatible store instead of the shared volume (docs/fleet.md); credentials: the standard
  # AWS_* variables (add them to the Secret) or the pod's IAM role.
  # IMITATOR_BLOB_URL: s3://my-bucket/imitator
  # IMITATOR_S3_ENDPOINT_URL: http://minio.storage.svc:9000
