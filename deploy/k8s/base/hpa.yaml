# Scales on requests waiting in the engine's queues (drivepi_queue_depth, summed over its prefill,
# occupancy, trajectory and decode queues per pod), served to the HPA by prometheus-adapter with the rule in
# deploy/k8s/addons/prometheus-adapter-values.yaml. CPU would be a poor signal: a busy replica is at
# 100% CPU whether or not anyone waits.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drivepi
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: drivepi
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: drivepi_queue_depth
        # Half a prefill batch (DRIVEPI_MAX_BATCH_SIZE=8) waiting per replica, on average.
        target:
          type: AverageValue
          averageValue: "4"
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    # Slowly down: a removed replica takes its cached scenes with it (clients re-upload them).
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
