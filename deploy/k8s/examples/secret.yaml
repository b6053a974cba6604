# The Secret both Deployments read. Placeholders only: create your own, e.g.
#   kubectl create secret generic imitator-secrets -n NAMESPACE \
#     --from-literal=IMITATOR_DATABASE_URL='postgresql://imitator:PASSWORD@postgres:5432/imitator' \
#     --from-literal=IMITATOR_QUEUE_URL='amqp://imitator:PASSWORD@rabbitmq:5672/%2F' \
#     --from-literal=IMITATOR_OWNER_SECRET="$(python3 -c 'import secrets; print(secrets.token_hex(32))')" \
#     --from-literal=IMITATOR_API_KEYS="$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')"
apiVersion: v1
kind: Secret
metadata:
  name: imitator-secrets
  labels:
    app.kubernetes.io/name: imitator
type: Opaque
stringData:
  IMITATOR_DATABASE_URL: postgresql://imitator:CHANGE-ME@postgres:5432/imitator
  IMITATOR_QUEUE_URL: amqp://imitator:CHANGE-ME@rabbitmq:5672/%2F
  IMITATOR_OWNER_SECRET: CHANGE-ME
  IMITATOR_API_KEYS: CHANGE-ME
