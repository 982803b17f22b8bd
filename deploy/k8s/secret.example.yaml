# Optional: turns bearer-token auth on. Not applied by kustomization.yaml; create it yourself:
#   kubectl create secret generic ganplan-token --from-literal=token="$(openssl rand -hex 32)"
# or edit a copy of this file (never commit a real token).
apiVersion: v1
kind: Secret
metadata:
  name: ganplan-token
type: Opaque
stringData:
  token: change-me
