# Local stack: Redis, one API replica, two workers sharing the cameras through leases.
services:
  redis:
    image: redis:7
    command: ["redis-server", "--appendonly", "yes"]
  api:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["api", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      CRASHCAST_REDIS_URL: redis://redis:6379/0
      CRASHCAST_API_KEYS: ${CRASHCAST_API_KEYS:-}
    ports: ["8000:8000"]
    depends_on: [redis]
  worker:
    build: {context: .., dockerfile: docker/Dockerfile}
    command: ["worker"]
    environment:
      CRASHCAST_REDIS_URL: redis://redis:6379/0
    deploy: {replicas: 2}
    depends_on: [redis]
