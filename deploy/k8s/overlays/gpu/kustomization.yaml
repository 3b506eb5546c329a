# GPU replicas: one NVIDIA GPU each, bf16, the CUDA build of the image (README: "Container image").
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
configMapGenerator:
  - name: drivepi-settings
    behavior: merge
    literals:
      - DRIVEPI_DEVICE=cuda
      - DRIVEPI_DTYPE=bfloat16
      # On a GPU the prefix KV of cached scenes lives in GPU memory: size this to what the model
      # leaves free (docs/deploy.md, "GPU notes").
      - DRIVEPI_SCENE_CACHE_BYTES=8589934592
      - DRIVEPI_MAX_BATCH_SIZE=16
      - DRIVEPI_MAX_RUNNING=64
      - DRIVEPI_MAX_QUEUE=128
images:
  - name: drivepi-serve
    newTag: 0.1.0-cu128
patches:
  - path: deployment-gpu.yaml
  - path: hpa-gpu.yaml
