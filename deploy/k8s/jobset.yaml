# The JobSet variant (needs the JobSet CRD and controller,
# kubernetes-sigs/jobset): the coordinator and the workers as two
# replicated Jobs of one JobSet. JobSet makes the headless Service itself
# (named after the JobSet: pods resolve as
# <jobset>-<replicatedJob>-<jobIndex>-<podIndex>.<jobset>), and on any
# failure recreates every Job, up to failurePolicy.maxRestarts: the new
# generation resumes from the latest checkpoint on the PVC.
# Uses configmap.yaml, secret.yaml and pvc.yaml; not headless-service.yaml.
apiVersion: jobset.x-k8s.io/v1alpha2
kind: JobSet
metadata:
  name: nf-train
  labels:
    nf.dev/job: nf-train
spec:
  failurePolicy:
    maxRestarts: 3
    rules:
      # fatal exit codes (usage, data, non-finite, resume) are not retried
      - action: FailJobSet
        onJobFailureReasons: [PodFailurePolicy]
  network:
    enableDNSHostnames: true
    publishNotReadyAddresses: true
  replicatedJobs:
    - name: coordinator
      replicas: 1
      template:
        spec:
          completions: 1
          parallelism: 1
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
              containers:
                - name: coordinator
                  image: nf-train:latest
                  command: [coordinator, serve]
                  args:
                    - --world-size=4
                    - --rdzv-host=0.0.0.0
                    - --rdzv-port=29400
                    - --metrics-port=9399
                    - --config=/etc/nf/run.toml
                    - --rdzv-timeout-ms=900000
                  env:
                    - name: NF_JOB_TOKEN
                      valueFrom:
                        secretKeyRef: {name: nf-train-token, key: token}
                  ports:
                    - {name: rdzv, containerPort: 29400}
                    - {name: coord-metrics, containerPort: 9399}
                  volumeMounts:
                    - {name: config, mountPath: /etc/nf, readOnly: true}
                    - {name: checkpoints, mountPath: /ckpt}
              volumes:
                - name: config
                  configMap: {name: nf-train-config}
                - name: checkpoints
                  persistentVolumeClaim: {claimName: nf-train-checkpoints}
    - name: workers
      replicas: 1
      template:
        spec:
          completionMode: Indexed
          completions: 4
          parallelism: 4
          backoffLimit: 0
          podFailurePolicy:
            rules:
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
              terminationGracePeriodSeconds: 180
              containers:
                - name: worker
                  image: nf-train:latest
                  command: [worker, train, --config, /etc/nf/run.toml]
                  env:
                    - name: NF_RDZV_ENDPOINT
                      value: nf-train-coordinator-0-0.nf-train:29400
                    - name: NF_JOB_TOKEN
                      valueFrom:
                        secretKeyRef: {name: nf-train-token, key: token}
                    - name: NF_COLLECTIVE_HOST
                      valueFrom:
                        fieldRef: {fieldPath: status.podIP}
                    - name: NCCL_DEBUG
                      value: WARN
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
                - name: dshm
                  emptyDir: {medium: Memory, sizeLimit: 16Gi}
