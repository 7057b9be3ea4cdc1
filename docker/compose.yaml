# The service and a simulated fleet on one compose network; the fleet's vehicles send MAVLink over
# UDP to the service by its compose name. From the repository root:
#
#   docker compose -f docker/compose.yaml up --build
#   curl -H 'X-API-Key: dev-only-key-change-me-0123456789' http://127.0.0.1:8000/v1/vehicles
#
# The web view and the API docs are at http://127.0.0.1:8000/ and /docs.

x-image: &image
  image: trajcast:latest
  build:
    context: ..                    # the repository root (see .dockerignore)
    dockerfile: docker/Dockerfile

services:
  trajcast:
    <<: *image
    # the image's command: trajcast serve --host 0.0.0.0 --mavlink udpin:0.0.0.0:14550
    ports:
      - "8000:8000"                # REST API, /docs, the web view
      # - "14550:14550/udp"        # uncomment for vehicles outside compose (PX4 SITL, a real link)
    volumes:
      - trajcast-data:/data        # the model registry and the flight database
    environment:
      TRAJCAST_REGISTRY: /data/registry
      TRAJCAST_FLIGHTS_DB: /data/flights.sqlite
      # Development only: one API key with every scope (keys are at least 16 characters). In
      # production remove it and set TRAJCAST_JWKS_URL and TRAJCAST_JWT_AUDIENCE (OAuth2 / JWT).
      TRAJCAST_API_KEYS: '{"dev-only-key-change-me-0123456789": "trajcast.read trajcast.write trajcast.admin"}'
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
