# kubectl apply -k docker/k8s   (set the namespace and the image for your site,
# e.g. with `kustomize edit set image suction-grasp=registry.example/suction-grasp:0.1.0`)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: suction-grasp
resources:
  - configmap.yaml
  - secret.yaml
  - pvc.yaml
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: suction-grasp
    newTag: 0.1.0
