# crowdset service image:
#   docker build -t crowdset . && docker run -p 8000:8000 -v crowdset:/data crowdset
# $PORT and $WEB_CONCURRENCY set the port and the number of server processes; replicas that start together
# migrate one at a time (app/migrate.py holds a lock), so every replica may run `crowdset migrate`.
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PORT=8000 WEB_CONCURRENCY=1 \
    CROWDSET_DATABASE_URL=sqlite:////data/crowdset.db \
    CROWDSET_LOG_FORMAT=json CROWDSET_MEDIA_ROOT=/data/media CROWDSET_EXPORTS_ROOT=/data/exports CROWDSET_SOURCES_ROOT=/data/sources
# pg_dump for `crowdset backup` on PostgreSQL.
RUN apt-get update && apt-get install -y --no-install-recommends postgresql-client \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY requirements/runtime.txt pyproject.toml README.md ./
# The service's own set only (requirements/runtime.txt, with hashes): training and test tools stay out.
RUN pip install --no-cache-dir --require-hashes -r runtime.txt
COPY . .
RUN pip install --no-cache-dir --no-deps --no-build-isolation . && useradd --create-home crowdset && mkdir -p /data && chown crowdset /data
USER crowdset
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"PORT\"]}/healthz/ready', timeout=4)"
CMD ["sh", "-c", "crowdset migrate && exec crowdset serve --host 0.0.0.0 --port \"$PORT\" --workers \"$WEB_CONCURRENCY\""]
