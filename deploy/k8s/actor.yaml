# Actors: stateless; `replicas` is the scaling knob
# (kubectl scale deployment/cmappo-actor --replicas=32).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cmappo-actor
  labels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: actor}
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: actor}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      terminationGracePeriodSeconds: 15
      containers:
        - name: actor
          image: cmappo:latest
          imagePullPolicy: IfNotPresent
          args:
            - actor
            - --connect=http://cmappo-learner:50051
            - --envs=8
          env:
            - name: CMAPPO_TOKEN
              valueFrom:
                secretKeyRef: {name: cmappo-token, key: token}
            # The pod name starts the actor id in the learner's logs and metrics.
            - name: HOSTNAME
              valueFrom:
                fieldRef: {fieldPath: metadata.name}
          resources:
            # One stepping thread plus the client.
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "1", memory: 512Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
