# crowdset service image: `docker build -t crowdset . && docker run -p 8000:8000 -v crowdset:/data crowdset`
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 \
    CROWDSET_DATABASE_URL=sqlite:////data/crowdset.db \
    CROWDSET_MEDIA_ROOT=/data/media CROWDSET_EXPORTS_ROOT=/data/exports CROWDSET_SOURCES_ROOT=/data/sources
WORKDIR /app
COPY requirements.lock pyproject.toml README.md ./
# torch serves the training hooks only; the service image leaves it out.
RUN grep -v '^torch==' requirements.lock > /tmp/req.txt && pip install --no-cache-dir -r /tmp/req.txt
COPY . .
RUN pip install --no-cache-dir --no-deps . && useradd --create-home crowdset && mkdir -p /data && chown crowdset /data
USER crowdset
VOLUME /data
EXPOSE 8000
CMD ["sh", "-c", "crowdset migrate && exec crowdset serve --host 0.0.0.0 --port 8000"]
