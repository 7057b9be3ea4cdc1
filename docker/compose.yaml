# The service and a simulated fleet on one compose network; the fleet's vehicles send MAVLink over
# UDP to the service by its compose name. From the repository root:
#
#   export TRAJCAST_API_KEY=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose -f docker/compose.yaml up --build
#   curl -H "X-API-Key: $TRAJCAST_API_KEY" http://127.0.0.1:8000/v1/vehicles
#
# The web view and the API docs are at http://127.0.0.1:8000/ and /docs.
#
# This file ships no key: compose refuses to start until TRAJCAST_API_KEY is set (16+ characters; it
# gets every scope). The HTTP port is published on 127.0.0.1, this machine only: Docker's published
# ports bypass the host's firewall, and a development key should not face the network. To serve
# other machines set TRAJCAST_PUBLISH_HOST=0.0.0.0 and TRAJCAST_ALLOWED_HOSTS='["the.name.they.use"]'
# (see "Listen addresses" in docs/service.md).

x-image: &image
  image: trajcast:latest
  build:
    context: ..                    # the repository root (see .dockerignore)
    dockerfile: docker/Dockerfile

services:
  trajcast:
    <<: *image
    # the image's command: trajcast serve --host 0.0.0.0 --mavlink udpin:0.0.0.0:14550 (all of the
    # container's interfaces: what reaches them is what is published below, and the compose network)
    ports:
      - "${TRAJCAST_PUBLISH_HOST:-127.0.0.1}:8000:8000"   # REST API, /docs, the web view
      # vehicles outside compose: PX4 SITL on this machine as it is; a real link needs TRAJCAST_PUBLISH_HOST=0.0.0.0
      # - "${TRAJCAST_PUBLISH_HOST:-127.0.0.1}:14550:14550/udp"
    volumes:
      - trajcast-data:/data        # the model registry and the flight database
    environment:
      TRAJCAST_REGISTRY: /data/registry
      TRAJCAST_FLIGHTS_DB: /data/flights.sqlite
      # Development: one API key with every scope, from the environment. In production set
      # TRAJCAST_JWKS_URL and TRAJCAST_JWT_AUDIENCE instead (OAuth2 / JWT).
      TRAJCAST_API_KEYS: '{"${TRAJCAST_API_KEY:?set TRAJCAST_API_KEY to a random key of 16 or more characters, see the top of docker/compose.yaml}": "trajcast.read trajcast.write trajcast.admin"}'
      # Host names besides localhost and 127.0.0.1 that clients use to reach the service (JSON list)
      TRAJCAST_ALLOWED_HOSTS: '${TRAJCAST_ALLOWED_HOSTS:-[]}'
      # the shared ENU frame's origin (lat_deg, lon_deg, alt_m): the converging scenario's reference
      TRAJCAST_REFERENCE: "[47.397742, 8.545594, 488.0]"
      TRAJCAST_DEFAULT_VEHICLE_TYPE: paper-quadrotor
      TRAJCAST_H_SEP_M: "50"
      TRAJCAST_V_SEP_M: "15"
    restart: unless-stopped

  fleet:
    <<: *image
    # two simulated quadrotors that lose separation at t = 60.1 s, sending to the service by name
    command: ["trajcast", "fleet", "--scenario", "converging", "--target", "udp:trajcast:14550"]
    environment:
      NUMBA_NUM_THREADS: "1"       # a small fleet steps fastest on one thread
    depends_on:
      trajcast:
        condition: service_healthy
    healthcheck:
      disable: true                # the image's check asks the service's port, which the fleet has not

volumes:
  trajcast-data:
