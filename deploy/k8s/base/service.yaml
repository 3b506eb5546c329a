apiVersion: v1
kind: Service
metadata:
  name: drivepi
  labels:
    app.kubernetes.io/name: drivepi
spec:
  selector:
    app.kubernetes.io/name: drivepi
  ports:
    - name: http
      port: 80
      targetPort: http
