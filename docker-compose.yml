# Several replicas of the service behind one load balancer, sharing their sessions through Redis:
#
#   docker compose up --build        # then: curl localhost:8000/readyz
#
# Every replica reads and writes each session's window in Redis (PARCO_REDIS_URL), so any replica can
# answer any request: the load balancer is plain round robin, with no sticky sessions, and a replica
# that dies or restarts loses nothing a client was told was stored. Each replica keeps only derived
# products (fields, meshes), rebuilt from Redis when another replica moved a window on. To run more
# replicas, add parco-4 ... here and in deploy/nginx.conf.
#
# The image needs the Redis client (the 'redis' extra: `pip install ".[redis]"` in the Dockerfile).

x-replica: &replica
  build: .
  image: parco-sdf:latest
  environment:
    PARCO_REDIS_URL: redis://redis:6379/0
    PARCO_HOST: 0.0.0.0
    PARCO_PORT: "8000"
    PARCO_GRPC_PORT: "50051"
    PARCO_MAX_SESSIONS: "256"           # across all replicas: the cap is kept in Redis
    PARCO_MAX_BODY_BYTES: "67108864"    # 64 MiB, as client_max_body_size in deploy/nginx.conf
  depends_on:
    redis:
      condition: service_healthy
  restart: unless-stopped
  # The image's HEALTHCHECK polls /readyz: the load balancer starts once the replicas are ready.

services:
  redis:
    image: redis:7-alpine
    # appendonly: sessions survive a Redis restart too. noeviction: under memory pressure Redis refuses
    # writes (the service answers errors) rather than silently dropping windows; size it for
    # max_sessions windows (a few tens of KB each for the bundled model).
    command: ["redis-server", "--appendonly", "yes", "--maxmemory-policy", "noeviction"]
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  parco-1: *replica
  parco-2: *replica
  parco-3: *replica

  lb:
    image: nginx:1.28-alpine   # 1.27.3+: upstream servers re-resolved at run time ("resolve")
    ports:
      - "8000:80"
      - "50051:50051"                   # gRPC (grpc_pass to the replicas' 50051)
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    depends_on:
      parco-1:
        condition: service_healthy
      parco-2:
        condition: service_healthy
      parco-3:
        condition: service_healthy
    restart: unless-stopped

volumes:
  redis-data:
