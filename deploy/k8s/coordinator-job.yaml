# `coordinator serve`: rendezvous, heartbeats and job metrics for the
# workers of indexed-job.yaml. It does not start or restart pods (that is
# the Job controller's); with backoffLimit 0 on both Jobs a failure ends the
# run, and re-applying resumes from the latest checkpoint on the PVC.
# jobset.yaml is the variant that restarts everything automatically.
apiVersion: batch/v1
kind: Job
metadata:
  name: nf-train-coordinator
  labels:
    nf.dev/job: nf-train
    nf.dev/role: coordinator
spec:
  backoffLimit: 0
  template:
    metadata:
      labels:
        nf.dev/job: nf-train
        nf.dev/role: coordinator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9399"
        prometheus.io/path: /metrics
    spec:
      restartPolicy: Never
      hostname: coordinator
      subdomain: nf-train
      containers:
        - name: coordinator
          image: nf-train:latest
          command: [coordinator, serve]
          args:
            - --world-size=4            # = the workers Job's completions
            - --rdzv-host=0.0.0.0
            - --rdzv-port=29400
            - --metrics-port=9399
            - --config=/etc/nf/run.toml
            - --rdzv-timeout-ms=900000  # image pulls and GPU node scale-up take a while
          env:
            - name: NF_JOB_TOKEN
              valueFrom:
                secretKeyRef: {name: nf-train-token, key: token}
          ports:
            - {name: rdzv, containerPort: 29400}
            - {name: coord-metrics, containerPort: 9399}
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 2Gi}
          volumeMounts:
            - {name: config, mountPath: /etc/nf, readOnly: true}
            - {name: checkpoints, mountPath: /ckpt}
      volumes:
        - name: config
          configMap: {name: nf-train-config}
        - name: checkpoints
          persistentVolumeClaim: {claimName: nf-train-checkpoints}
