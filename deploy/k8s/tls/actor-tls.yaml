apiVersion: apps/v1
kind: Deployment
metadata:
  name: cmappo-actor
spec:
  template:
    spec:
      containers:
        - name: actor
          args:
            - actor
            - --connect=https://cmappo-learner:50051
            - --envs=8
            - --tls-ca=/ca/ca.pem
          volumeMounts:
            - {name: ca, mountPath: /ca, readOnly: true}
      volumes:
        - name: ca
          configMap: {name: cmappo-ca}
