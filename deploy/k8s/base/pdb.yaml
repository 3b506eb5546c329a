# maxUnavailable, not minAvailable: it allows a node drain at any replica count, one pod at a time.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: drivepi
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: drivepi
