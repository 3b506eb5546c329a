apiVersion: apps/v1
kind: Deployment
metadata:
  name: drivepi
spec:
  template:
    spec:
      # GPU nodes are commonly tainted so that only pods asking for a GPU land there.
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      containers:
        - name: drivepi
          resources:
            # Host memory: the preprocessed scenes stay in host RAM (the KV goes to the GPU), plus
            # the checkpoint while it is copied to the device.
            requests:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
            limits:
              cpu: "4"
              memory: 16Gi
              nvidia.com/gpu: 1
          # CUDA initialisation and a larger checkpoint take longer: 120 × 5 s = 10 minutes.
          startupProbe:
            failureThreshold: 120
