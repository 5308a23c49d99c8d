# Checkpoints (and the metrics log) survive pod and Job restarts here;
# every worker mounts it (ReadWriteMany: rank 0 writes model.safetensors,
# every rank its optimizer shard with shard = "optimizer").
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: nf-train-checkpoints
  labels:
    nf.dev/job: nf-train
spec:
  # an RWX storage class (NFS, CephFS, Filestore, EFS, ...):
  # storageClassName: nfs
  accessModes: [ReadWriteMany]
  resources:
    requests:
      storage: 1Ti
