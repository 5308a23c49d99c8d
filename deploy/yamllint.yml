# yamllint config for deploy/ and dashboards/ (tests/tests/deploy_config.rs):
#   yamllint -c deploy/yamllint.yml deploy dashboards
extends: default
rules:
  line-length:
    max: 120
  # Kubernetes manifests separate documents with ---; other files need none
  document-start: disable
  truthy:
    allowed-values: ['true', 'false']
    check-keys: false
  comments:
    min-spaces-from-content: 1
