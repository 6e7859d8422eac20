# crowdset scaled out: PostgreSQL, Redis (the rate limits every replica shares), two app replicas behind
# nginx, and a job worker. docs/operations.md says how to run it; tests/deploy/test_compose_stack.py builds
# the same stack from these files with processes (no container engine runs in CI) and drives a campaign
# through the proxy.
#
#   docker compose up -d --build
#   docker compose exec app1 crowdset token create --name admin   # the admin token, shown once
#   curl -H "Authorization: Bearer $TOKEN" http://localhost:8080/api/v1/projects

x-app: &app
  build: .
  image: crowdset:local
  restart: unless-stopped
  environment:
    # Change the password here and in the postgres service below.
    CROWDSET_DATABASE_URL: postgresql+psycopg://crowdset:crowdset@postgres:5432/crowdset
    CROWDSET_RATE_LIMIT_STORAGE: redis://redis:6379/0
    # nginx's address: only its X-Forwarded-For and -Proto are believed.
    CROWDSET_TRUSTED_PROXIES: '["172.30.0.10"]'
    # Jobs (consolidations, exports, stage transitions) run on the worker, not on the replicas serving.
    CROWDSET_JOB_WORKER: "false"
    WEB_CONCURRENCY: "1"
  volumes:
    - data:/data  # media and exports: every replica serves what the worker wrote
  depends_on:
    postgres: {condition: service_healthy}
    redis: {condition: service_healthy}
  networks: [backend]

services:
  postgres:
    image: postgres:15
    restart: unless-stopped
    environment:
      POSTGRES_USER: crowdset
      POSTGRES_PASSWORD: crowdset
      POSTGRES_DB: crowdset
    volumes:
      - postgres:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "crowdset", "-d", "crowdset"]
      interval: 5s
      timeout: 5s
      retries: 20
    networks: [backend]

  redis:
    image: redis:7
    restart: unless-stopped
    # Only rate-limit windows live here: nothing to persist.
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 5s
      retries: 20
    networks: [backend]

  # Two replicas of the image's own command (migrate under a lock, then serve on $PORT, 8000).
  app1: *app
  app2: *app

  worker:
    <<: *app
    command: ["sh", "-c", "crowdset migrate && exec crowdset worker"]
    healthcheck:
      disable: true  # the image's health check asks HTTP, which a worker does not serve

  nginx:
    image: nginx:1.27
    restart: unless-stopped
    volumes:
      - ./deploy/nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8080:8080"
    depends_on:
      app1: {condition: service_healthy}
      app2: {condition: service_healthy}
    networks:
      backend: {ipv4_address: 172.30.0.10}

networks:
  backend:
    ipam:
      config:
        - subnet: 172.30.0.0/24

volumes:
  data:
  postgres:
