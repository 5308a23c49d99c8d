# Stable DNS for the job's pods: pods with `subdomain: nf-train` and a
# hostname get <hostname>.nf-train.<namespace>.svc. The coordinator pod is
# coordinator.nf-train (rendezvous 29400, job metrics 9399); worker i of the
# Indexed Job is nf-train-workers-<i>.nf-train.
apiVersion: v1
kind: Service
metadata:
  name: nf-train
  labels:
    nf.dev/job: nf-train
spec:
  clusterIP: None
  # resolve pods before they are ready (the workers dial the coordinator at start)
  publishNotReadyAddresses: true
  selector:
    nf.dev/job: nf-train
  ports:
    - name: rdzv
      port: 29400
    - name: coord-metrics
      port: 9399
    - name: metrics
      port: 9400
