# DrivePI Serve on Kubernetes: render with `kubectl kustomize deploy/k8s/overlays/cpu` (or gpu).
# Before the first apply, create the API key file this base turns into a Secret (it is git-ignored):
#   printf 'DRIVEPI_API_KEY=%s\n' "$(openssl rand -hex 32)" > deploy/k8s/base/api-key.env
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: drivepi
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - servicemonitor.yaml
  - ingress.yaml
# Generated with a content hash in the name: changing a setting or the key rolls the pods, which read
# their environment only at start.
configMapGenerator:
  - name: drivepi-settings
    envs:
      - settings.env
secretGenerator:
  - name: drivepi-api-key
    envs:
      - api-key.env
images:
  - name: drivepi-serve
    newTag: 0.1.0
