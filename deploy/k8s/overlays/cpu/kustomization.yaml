# CPU replicas: the embedded tiny model, fp32, two whole cores each (the base's resources).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
configMapGenerator:
  - name: drivepi-settings
    behavior: merge
    literals:
      - DRIVEPI_DEVICE=cpu
images:
  - name: drivepi-serve
    newTag: 0.1.0
