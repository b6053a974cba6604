# The shared data directory: every API and worker pod mounts it read-write at once, so it must be ReadWriteMany
# (NFS, CephFS, EFS, Azure Files ...). Set storageClassName to such a class if the cluster's default is not one.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: imitator-data
  labels:
    app.kubernetes.io/name: imitator
spec:
  accessModes: ["ReadWriteMany"]
  resources:
    requests:
      storage: 50Gi
