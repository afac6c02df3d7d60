# docker/compose.yaml without a registry (docker/README.md, "Without a registry"): the same stack on images built
# here from the local Debian base (scripts/base_image.sh, docker/base-image.lock) instead of pulled ones.
# Redis and PostgreSQL become Debian 12's redis-server and PostgreSQL 15 (docker/Dockerfile.redis,
# docker/Dockerfile.postgres: the official images' contract for what compose.yaml uses); the hairlook images
# build on the local base. Set HAIRLOOK_BASE_IMAGE in docker/.env to `scripts/base_image.sh --print`, then:
#
#   docker compose -f docker/compose.yaml -f docker/compose.local.yaml up -d --build
#
# or build with `make images IMAGES="api worker redis postgres"` and leave --build out (the tags are the same).
services:
  redis:
    image: hairlook-redis:0.1.0
    build:
      context: ..
      dockerfile: docker/Dockerfile.redis
      args:
        BASE_IMAGE: ${HAIRLOOK_BASE_IMAGE:?set HAIRLOOK_BASE_IMAGE in docker/.env (scripts/base_image.sh --print)}

  postgres:
    image: hairlook-postgres:0.1.0
    build:
      context: ..
      dockerfile: docker/Dockerfile.postgres
      args:
        BASE_IMAGE: ${HAIRLOOK_BASE_IMAGE:?set HAIRLOOK_BASE_IMAGE in docker/.env (scripts/base_image.sh --print)}

  api:
    build:
      args:
        BASE_IMAGE: ${HAIRLOOK_BASE_IMAGE:?set HAIRLOOK_BASE_IMAGE in docker/.env (scripts/base_image.sh --print)}

  worker:
    build:
      args:
        BASE_IMAGE: ${HAIRLOOK_BASE_IMAGE:?set HAIRLOOK_BASE_IMAGE in docker/.env (scripts/base_image.sh --print)}

  worker-gpu0:
    build:
      args:
        BASE_IMAGE: ${HAIRLOOK_BASE_IMAGE:?set HAIRLOOK_BASE_IMAGE in docker/.env (scripts/base_image.sh --print)}

  worker-gpu1:
    build:
      args:
        BASE_IMAGE: ${HAIRLOOK_BASE_IMAGE:?set HAIRLOOK_BASE_IMAGE in docker/.env (scripts/base_image.sh --print)}
