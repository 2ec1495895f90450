apiVersion: apps/v1
kind: Deployment
metadata:
  name: cmappo-learner
spec:
  template:
    spec:
      containers:
        - name: learner
          args:
            - learner
            - serve
            - --listen=0.0.0.0:50051
            - --metrics=0.0.0.0:9100
            - --run-dir=/data/run
            - --resume
            - --preset=default
            - --tls-cert=/tls/tls.crt
            - --tls-key=/tls/tls.key
          # The kubelet's gRPC probe does not speak TLS: probe with the binary.
          readinessProbe:
            grpc: null
            exec:
              command: [learner, health, --connect=https://127.0.0.1:50051, --tls-ca=/tls/tls.crt, --tls-domain=cmappo-learner]
          livenessProbe:
            grpc: null
            exec:
              command: [learner, health, --connect=https://127.0.0.1:50051, --tls-ca=/tls/tls.crt, --tls-domain=cmappo-learner]
          volumeMounts:
            - {name: tls, mountPath: /tls, readOnly: true}
      volumes:
        - name: tls
          secret: {secretName: cmappo-tls}
