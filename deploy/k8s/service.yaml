apiVersion: v1
kind: Service
metadata:
  name: ganplan
  labels: { app.kubernetes.io/name: ganplan }
spec:
  type: ClusterIP
  selector: { app.kubernetes.io/name: ganplan }
  ports:
    - { name: http, port: 80, targetPort: http }
