# Helm values for ingress-nginx (https://kubernetes.github.io/ingress-nginx):
#   helm upgrade --install ingress-nginx ingress-nginx/ingress-nginx -n ingress-nginx --create-namespace \
#     -f deploy/k8s/addons/ingress-nginx-values.yaml
# The http-snippet defines $drivepi_scene_id, which the DrivePI Ingress hashes on
# (nginx.ingress.kubernetes.io/upstream-hash-by). It is deploy/nginx/scene-affinity.conf verbatim
# (a test keeps them equal): map{} is only allowed at http level, which no Ingress annotation reaches.
# http-snippet is a key of the controller's ConfigMap, set by whoever runs the controller, not an
# Ingress annotation: allow-snippet-annotations (off by default since 1.9) is about the annotations.
controller:
  config:
    http-snippet: |
      # Scene affinity: $drivepi_scene_id is the key nginx hashes to pick a replica, so every request about
      # one scene reaches the replica whose cache holds it. http{} context: the local two-replica run
      # includes this file, and the ingress-nginx controller takes it verbatim as its http-snippet
      # (deploy/k8s/addons/ingress-nginx-values.yaml; a test keeps the two identical).
      #
      # 1. /v1/scenes/<id>/... carries the id in the path (answer, occupancy, trajectory, status, delete).
      # 2. An upload (POST /v1/scenes) or a one-shot POST /v1/infer carries it in X-DrivePI-Scene-Id: the
      #    Python client sends the SHA-256 it computed, so a re-upload after a 404 lands where it is needed.
      # 3. Anything else (curl uploads without the header, /v1/models) spreads by request id.
      map $http_x_drivepi_scene_id $drivepi_scene_from_header {
          ""      $request_id;
          default $http_x_drivepi_scene_id;
      }
      map $uri $drivepi_scene_id {
          "~^/v1/scenes/(?<drivepi_path_scene>[^/]+)"  $drivepi_path_scene;
          default                                      $drivepi_scene_from_header;
      }
