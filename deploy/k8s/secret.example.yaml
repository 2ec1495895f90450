# The shared bearer token. Make your own rather than applying this one:
#   kubectl create secret generic cmappo-token --from-literal=token="$(head -c 24 /dev/urandom | base64)"
apiVersion: v1
kind: Secret
metadata:
  name: cmappo-token
  labels: {app.kubernetes.io/name: cmappo}
type: Opaque
stringData:
  token: change-me
