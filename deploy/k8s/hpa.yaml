# Scale on CPU: a planner at its CPU limit is saturated (plans are CPU-bound). The
# service answers 503 + Retry-After when its queue is full; the client retries.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: ganplan
spec:
  scaleTargetRef: { apiVersion: apps/v1, kind: Deployment, name: ganplan }
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: { type: Utilization, averageUtilization: 70 }
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies: [{ type: Pods, value: 2, periodSeconds: 30 }]
    scaleDown:
      stabilizationWindowSeconds: 300
      policies: [{ type: Pods, value: 1, periodSeconds: 60 }]
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: ganplan
spec:
  minAvailable: 1
  selector:
    matchLabels: { app.kubernetes.io/name: ganplan }
