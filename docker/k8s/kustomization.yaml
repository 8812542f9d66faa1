# kubectl apply -k docker/k8s      (namespace "ispa"; nginx.yaml names it in its resolver
# target ispa-replicas.ispa.svc.cluster.local: change both together)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: ispa
resources:
  - namespace.yaml
  - ispa.yaml
  - nginx.yaml
images:
  - name: registry.example.com/ispa
    newTag: 0.1.0
