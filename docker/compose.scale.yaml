# Scale-out on Redis (docs/scale.md): Redis, three trajcast replicas sharing one live picture and one
# model registry, and a simulated fleet. docker/compose.yaml stays the single-process default. From
# the repository root:
#
#   export TRAJCAST_API_KEY=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   export TRAJCAST_REDIS_PASSWORD=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose -f docker/compose.scale.yaml up --build
#   curl -H "X-API-Key: $TRAJCAST_API_KEY" http://127.0.0.1:8001/v1/vehicles    # or :8002, :8003
#
# Any replica answers any request with the same picture; put a load balancer of your own in front of
# the three published ports. Each replica listens for MAVLink on a UDP port of its own (14551, 14552,
# 14553: several ground links); the fleet sends to trajcast-1. Fine-tune jobs go to a queue in Redis
# that every replica works, and an activation on one replica serves on all of them within a second.
#
# Neither key is in this file: compose refuses to start until both are set (16+ characters). Redis is
# reached on the compose network only, with that password; its data (the job queue and records) is
# kept in the redis-data volume (append-only file). The published ports are on 127.0.0.1 unless
# TRAJCAST_PUBLISH_HOST says otherwise (see the top of docker/compose.yaml).

x-image: &image
  image: trajcast:latest
  build:
    context: ..                    # the repository root (see .dockerignore)
    dockerfile: docker/Dockerfile

x-replica-env: &replica-env
  TRAJCAST_REDIS_URL: redis://redis:6379/0
  TRAJCAST_REDIS_PASSWORD: "${TRAJCAST_REDIS_PASSWORD:?set TRAJCAST_REDIS_PASSWORD to a random password of 16 or more characters, see the top of docker/compose.scale.yaml}"
  TRAJCAST_REDIS_KEY_PREFIX: trajcast
  # every replica on the one registry volume (models, active.json, fine-tune data); flights per replica
  TRAJCAST_REGISTRY: /data/registry
  TRAJCAST_FLIGHTS_DB: /data/flights.sqlite
  TRAJCAST_API_KEYS: '{"${TRAJCAST_API_KEY:?set TRAJCAST_API_KEY to a random key of 16 or more characters, see the top of docker/compose.scale.yaml}": "trajcast.read trajcast.write trajcast.admin"}'
  TRAJCAST_ALLOWED_HOSTS: '${TRAJCAST_ALLOWED_HOSTS:-[]}'
  # required in Redis mode: the replicas' one ENU frame (lat_deg, lon_deg, alt_m), the converging scenario's
  TRAJCAST_REFERENCE: "[47.397742, 8.545594, 488.0]"
  TRAJCAST_DEFAULT_VEHICLE_TYPE: paper-quadrotor
  TRAJCAST_H_SEP_M: "50"
  TRAJCAST_V_SEP_M: "15"

x-replica: &replica
  <<: *image
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped

services:
  redis:
    image: redis:7.4-alpine
    # the password from the environment, not the command line (redis-cli reads it as REDISCLI_AUTH)
    command: ["sh", "-c", "exec redis-server --requirepass \"$$REDIS_PASSWORD\" --appendonly yes --dir /data"]
    environment:
      REDIS_PASSWORD: "${TRAJCAST_REDIS_PASSWORD:?set TRAJCAST_REDIS_PASSWORD to a random password of 16 or more characters, see the top of docker/compose.scale.yaml}"
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli ping | grep -q PONG"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  trajcast-1:
    <<: *replica
    command: ["trajcast", "serve", "--host", "0.0.0.0", "--mavlink", "udpin:0.0.0.0:14551"]
    ports:
      - "${TRAJCAST_PUBLISH_HOST:-127.0.0.1}:8001:8000"
    volumes:
      - trajcast-registry:/data/registry
      - trajcast-1-data:/data
    environment:
      <<: *replica-env
      TRAJCAST_REPLICA_ID: trajcast-1

  trajcast-2:
    <<: *replica
    command: ["trajcast", "serve", "--host", "0.0.0.0", "--mavlink", "udpin:0.0.0.0:14552"]
    ports:
      - "${TRAJCAST_PUBLISH_HOST:-127.0.0.1}:8002:8000"
    volumes:
      - trajcast-registry:/data/registry
      - trajcast-2-data:/data
    environment:
      <<: *replica-env
      TRAJCAST_REPLICA_ID: trajcast-2

  trajcast-3:
    <<: *replica
    command: ["trajcast", "serve", "--host", "0.0.0.0", "--mavlink", "udpin:0.0.0.0:14553"]
    ports:
      - "${TRAJCAST_PUBLISH_HOST:-127.0.0.1}:8003:8000"
    volumes:
      - trajcast-registry:/data/registry
      - trajcast-3-data:/data
    environment:
      <<: *replica-env
      TRAJCAST_REPLICA_ID: trajcast-3

  fleet:
    <<: *image
    # two simulated quadrotors that lose separation at t = 60.1 s, heard by trajcast-1's ground link
    command: ["trajcast", "fleet", "--scenario", "converging", "--target", "udp:trajcast-1:14551"]
    environment:
      NUMBA_NUM_THREADS: "1"       # a small fleet steps fastest on one thread
    depends_on:
      trajcast-1:
        condition: service_healthy
    healthcheck:
      disable: true                # the image's check asks the service's port, which the fleet has not

volumes:
  redis-data:
  trajcast-registry:
  trajcast-1-data:
  trajcast-2-data:
  trajcast-3-data:
