# kubectl apply -k deploy/k8s   (after creating the cmappo-token secret)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - learner.yaml
  - actor.yaml
images:
  - name: cmappo
    newName: cmappo
    newTag: latest
