# kubectl apply -k deploy/k8s
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - camera.yaml          # the installed camera (GANPLAN_CAMERA): put your calibration in it
  - deployment.yaml
  - service.yaml
  - hpa.yaml
images:
  - name: ganplan
    newTag: "0.1.0"
