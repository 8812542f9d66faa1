apiVersion: v1
kind: Namespace
metadata:
  name: ispa
  labels:
    app.kubernetes.io/part-of: ispa
    pod-security.kubernetes.io/enforce: restricted
