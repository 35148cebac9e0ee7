# Tableside service image: the FastAPI backend, the dashboard (static files) and the drivers.
# Build: docker compose build     Run: docker compose up -d   (see docs/deploy.md)
FROM python:3.11-slim-bookworm

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1

# OpenCV (headless) needs glib at runtime; v4l-utils lets an operator check a camera inside
# the container (`v4l2-ctl --list-devices`).
RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends libglib2.0-0 v4l-utils \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# Dependencies first (pinned by requirements.lock) so code edits do not reinstall them.
COPY pyproject.toml requirements.lock ./
RUN python -m venv /app/.venv \
 && /app/.venv/bin/pip install -c requirements.lock \
      $(python -c "import tomllib; print(' '.join(tomllib.load(open('pyproject.toml','rb'))['project']['dependencies']))")
COPY backend ./backend
COPY drivers ./drivers
COPY frontend ./frontend
COPY migrations ./migrations
RUN /app/.venv/bin/pip install --no-deps -c requirements.lock .

# An unprivileged user that may open serial ports (dialout) and cameras (video).
RUN useradd --system --uid 10001 --gid users --groups dialout,video --home-dir /data tableside \
 && mkdir -p /data && chown tableside:users /data
USER tableside
VOLUME ["/data"]
EXPOSE 8000 8080

# The health check asks the service itself; "degraded" (a device down) still answers 200 so a
# flaky sensor never makes Docker restart the whole service.
HEALTHCHECK --interval=15s --timeout=5s --start-period=40s --retries=3 \
  CMD ["/app/.venv/bin/python", "-c", "import urllib.request,sys; sys.exit(0 if urllib.request.urlopen('http://127.0.0.1:8000/api/health', timeout=4).status == 200 else 1)"]

# Migrate (idempotent) then serve; the compose file chooses --sim or --config.
ENTRYPOINT ["/bin/sh", "-c", "/app/.venv/bin/tableside migrate --db \"${TABLESIDE_DB:-/data/tableside.db}\" && exec /app/.venv/bin/tableside \"$@\"", "tableside"]
CMD ["serve", "--sim", "--host", "0.0.0.0", "--port", "8000", "--viz-port", "8080", "--db", "/data/tableside.db"]
