# TLS between actors and the learner:
#   kubectl create secret tls cmappo-tls --cert=cert.pem --key=key.pem
#     (a certificate for the name cmappo-learner)
#   kubectl create configmap cmappo-ca --from-file=ca.pem=ca.pem
#   kubectl apply -k deploy/k8s/tls
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../
patches:
  - path: learner-tls.yaml
  - path: actor-tls.yaml
