# The workers: an Indexed Job, one pod per GPU. Pod i gets
# JOB_COMPLETION_INDEX=i, which the worker takes as its rank (local rank 0,
# worker/src/env.rs); it joins the coordinator at NF_RDZV_ENDPOINT with the
# job token. completions = parallelism = the world size (and the
# coordinator's --world-size); backoffLimit 0 = gang failure.
#
# Deleting a pod (preemption, node drain) sends SIGTERM: every rank stops at
# the next step boundary, writes a checkpoint to the PVC and exits 6; the
# grace period below must cover one step plus a checkpoint write.
apiVersion: batch/v1
kind: Job
metadata:
  name: nf-train-workers
  labels:
    nf.dev/job: nf-train
    nf.dev/role: worker
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 0
  podFailurePolicy:
    rules:
      # fatal exit codes (nf_worker::exit::Exit): usage, data, non-finite, resume
      - action: FailJob
        onExitCodes:
          containerName: worker
          operator: In
          values: [2, 3, 5, 8]
  template:
    metadata:
      labels:
        nf.dev/job: nf-train
        nf.dev/role: worker
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9400"
        prometheus.io/path: /metrics
    spec:
      restartPolicy: Never
      subdomain: nf-train
      terminationGracePeriodSeconds: 180
      containers:
        - name: worker
          image: nf-train:latest
          command: [worker, train, --config, /etc/nf/run.toml]
          env:
            - name: NF_RDZV_ENDPOINT
              value: coordinator.nf-train:29400
            - name: NF_JOB_TOKEN
              valueFrom:
                secretKeyRef: {name: nf-train-token, key: token}
            # the address peers reach rank 0's TCP bootstrap on
            - name: NF_COLLECTIVE_HOST
              valueFrom:
                fieldRef: {fieldPath: status.podIP}
            - name: NCCL_DEBUG
              value: WARN
            - name: RUST_LOG
              value: info
          ports:
            - {name: metrics, containerPort: 9400}
          resources:
            limits:
              nvidia.com/gpu: 1
              memory: 120Gi
            requests:
              cpu: "12"
              memory: 100Gi
          volumeMounts:
            - {name: config, mountPath: /etc/nf, readOnly: true}
            - {name: checkpoints, mountPath: /ckpt}
            - {name: dshm, mountPath: /dev/shm}
      volumes:
        - name: config
          configMap: {name: nf-train-config}
        - name: checkpoints
          persistentVolumeClaim: {claimName: nf-train-checkpoints}
        # NCCL's shared-memory transport needs more than the default 64 MiB
        - name: dshm
          emptyDir: {medium: Memory, sizeLimit: 16Gi}
