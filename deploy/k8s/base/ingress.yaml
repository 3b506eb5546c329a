# ingress-nginx, hashing on the scene id so each scene's requests reach the replica that caches it.
# $drivepi_scene_id is defined by the controller's http-snippet (deploy/nginx/scene-affinity.conf,
# installed by deploy/k8s/addons/ingress-nginx-values.yaml); the hash is consistent, so adding or
# removing a replica moves only that replica's share of scenes.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: drivepi
  annotations:
    nginx.ingress.kubernetes.io/upstream-hash-by: "$drivepi_scene_id"
    # ≥ DRIVEPI_MAX_BODY_BYTES (64 MiB): a nuScenes keyframe with six JPEGs is several MiB.
    nginx.ingress.kubernetes.io/proxy-body-size: "64m"
    # > DRIVEPI_REQUEST_TIMEOUT_S (60): the service answers 504 itself before nginx gives up.
    nginx.ingress.kubernetes.io/proxy-read-timeout: "75"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "75"
    # Server-sent token streams go out as they are generated.
    nginx.ingress.kubernetes.io/proxy-buffering: "off"
spec:
  ingressClassName: nginx
  rules:
    - host: drivepi.example.com
      http:
        # The API and the web viewer (/ and /static); /metrics and the probes stay inside the cluster.
        paths:
          - path: /v1
            pathType: Prefix
            backend:
              service:
                name: drivepi
                port:
                  name: http
          - path: /
            pathType: Exact
            backend:
              service:
                name: drivepi
                port:
                  name: http
          - path: /static
            pathType: Prefix
            backend:
              service:
                name: drivepi
                port:
                  name: http
