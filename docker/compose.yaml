# Basil on PostgreSQL: `docker compose -f docker/compose.yaml up --build`.
# The admin key: set BASIL_ADMIN_KEY in the environment (or an .env file beside this one);
# when unset, the API generates one at first start and prints it once in its log.
name: basil

x-basil: &basil
  build:
    context: ..
    dockerfile: docker/Dockerfile
  image: basil:latest
  environment:
    BASIL_DATABASE_URL: postgresql://basil:${POSTGRES_PASSWORD:-basil}@db:5432/basil
    BASIL_ADMIN_KEY: ${BASIL_ADMIN_KEY:-}
  restart: unless-stopped

services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: basil
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-basil}
      POSTGRES_DB: basil
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U basil -d basil"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    <<: *basil
    command: ["api"]
    ports:
      - "${BASIL_PORT:-8000}:8000"
    volumes:
      - jaxcache:/var/cache/basil
    depends_on:
      db:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "python", "-c",
             "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=2)"]
      interval: 10s
      timeout: 3s
      start_period: 60s
      retries: 3

  worker:
    <<: *basil
    command: ["worker"]
    volumes:
      - jaxcache:/var/cache/basil
    depends_on:
      db:
        condition: service_healthy
      api:
        condition: service_healthy  # the API has migrated the schema by then
    healthcheck:
      test: ["CMD", "python", "-c",
             "from service.db import Database; from service.settings import Settings; Database.from_url(Settings().url).ping()"]
      interval: 30s
      timeout: 5s
      start_period: 30s
      retries: 3

volumes:
  pgdata:
  jaxcache:
