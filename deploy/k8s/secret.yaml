# The job token workers present to the coordinator (NF_JOB_TOKEN, at least
# 16 characters). Generate one per job instead of applying this placeholder:
#   kubectl create secret generic nf-train-token --from-literal=token="$(openssl rand -hex 24)"
apiVersion: v1
kind: Secret
metadata:
  name: nf-train-token
  labels:
    nf.dev/job: nf-train
type: Opaque
stringData:
  token: replace-me-with-openssl-rand-hex-24
