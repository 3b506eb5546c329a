# Fewer, larger replicas; one GPU each. A queue target twice the CPU one: a GPU clears a batch faster.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drivepi
spec:
  minReplicas: 2
  maxReplicas: 4
  metrics:
    - type: Pods
      pods:
        metric:
          name: drivepi_queue_depth
        target:
          type: AverageValue
          averageValue: "8"
