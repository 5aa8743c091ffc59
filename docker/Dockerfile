# One image for the API and the worker: `docker run IMAGE api` or `... worker` (see
# entrypoint.sh). Build from the repository root: docker build -f docker/Dockerfile .
FROM python:3.11-slim-bookworm AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY simulators simulators
COPY agents agents
COPY service service
COPY benchmarks benchmarks
COPY migrations migrations
RUN pip install --no-cache-dir --prefix=/install .

FROM python:3.11-slim-bookworm
ENV PYTHONUNBUFFERED=1 \
    BASIL_HOST=0.0.0.0 \
    BASIL_PORT=8000 \
    BASIL_DATA_DIR=/var/lib/basil \
    JAX_PLATFORMS=cpu \
    JAX_COMPILATION_CACHE_DIR=/var/cache/basil/jax
COPY --from=build /install /usr/local
COPY docker/entrypoint.sh /usr/local/bin/basil-entrypoint
RUN useradd --system --create-home --uid 10001 basil \
    && mkdir -p /var/lib/basil /var/cache/basil/jax \
    && chown -R basil /var/lib/basil /var/cache/basil
USER basil
EXPOSE 8000
VOLUME ["/var/lib/basil", "/var/cache/basil"]
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"BASIL_PORT\"]}/readyz', timeout=2)"
ENTRYPOINT ["basil-entrypoint"]
CMD ["api"]
