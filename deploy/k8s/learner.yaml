# The learner: one replica (it owns the run directory), a volume for the
# checkpoints, gRPC probes on the standard health service.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: cmappo-runs
  labels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: learner}
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cmappo-learner
  labels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: learner}
spec:
  replicas: 1
  # Never two learners on one run directory.
  strategy:
    type: Recreate
  selector:
    matchLabels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: learner}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      # SIGTERM: finish the update, write a checkpoint, exit.
      terminationGracePeriodSeconds: 120
      containers:
        - name: learner
          image: cmappo:latest
          imagePullPolicy: IfNotPresent
          args:
            - learner
            - serve
            - --listen=0.0.0.0:50051
            - --metrics=0.0.0.0:9100
            - --run-dir=/data/run
            - --resume
            - --preset=default
          env:
            - name: CMAPPO_TOKEN
              valueFrom:
                secretKeyRef: {name: cmappo-token, key: token}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9100}
          readinessProbe:
            grpc: {port: 50051, service: cmappo.v1.Learner}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051, service: cmappo.v1.Learner}
            initialDelaySeconds: 30
            periodSeconds: 20
            failureThreshold: 6
          resources:
            # Training uses two threads during an update plus the service.
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "4", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: runs, mountPath: /data}
      volumes:
        - name: runs
          persistentVolumeClaim: {claimName: cmappo-runs}
---
apiVersion: v1
kind: Service
metadata:
  name: cmappo-learner
  labels: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: learner}
spec:
  selector: {app.kubernetes.io/name: cmappo, app.kubernetes.io/component: learner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: metrics, port: 9100, targetPort: metrics}
