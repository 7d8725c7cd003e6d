# AntiGrounding services image: one image, six services (`python -m services.<name>`), chosen by the command.
#
#   docker build -f deploy/Dockerfile -t antigrounding .        (or: docker compose build)
#   docker run --rm antigrounding                                 prints `ag --help`
#
# The code finds configs/, configs/tasks/ and configs/views.toml relative to the project root, which
# shared/config.py takes to be the directory above the `shared` package. The project is therefore installed
# *editable* in /app (`pip install -e .`): the packages are imported from /app/shared and /app/services, so the
# project root is /app and /app/configs is found (a plain `pip install .` would put the root in site-packages).
FROM python:3.11-slim-bookworm

# Offscreen rendering. pybullet, opencv-python-headless, numpy, zenoh and ur-rtde wheels link only against glibc,
# libstdc++ and zlib (checked with ldd), so the default TinyRenderer needs nothing extra. These are for
# `[render] renderer = "egl"|"auto"`: pybullet's eglRenderer plugin dlopens libEGL.so.1 (glvnd, libegl1) and
# libGL.so.1 (libgl1); Mesa's EGL vendor library (libegl-mesa0) then renders surfaceless with the llvmpipe
# software driver (swrast_dri.so, libgl1-mesa-dri). No X server or GPU is needed.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /app

# Dependencies first, in their own layer: an editable install of empty package stubs pulls every dependency
# from pyproject.toml, so editing the code does not reinstall them. The editable finder maps the `shared` and
# `services` packages to /app/shared and /app/services, where the real code is copied next.
COPY pyproject.toml ./
RUN mkdir -p shared services \
    && touch shared/__init__.py services/__init__.py \
    && pip install --no-cache-dir -e . \
    && rm -rf shared services

# Only what the services need (no .venv, var/ or tests from the build context).
COPY shared/ shared/
COPY services/ services/
COPY configs/ configs/
COPY deploy/ deploy/

# Run as an unprivileged user; the code stays root-owned, read-only to it. /app/var holds the control service's
# episode store: it is created here, owned by that user, so a named volume mounted there starts out writable by
# it. The last check fails the build unless the packages import from /app (where configs/ is found) even when a
# process starts outside /app.
RUN useradd --system --uid 10001 --user-group --create-home --home-dir /home/ag ag \
    && mkdir -p /app/var \
    && chown ag:ag /app/var \
    && cd / && python -c "import services.twin, shared.config as c; assert str(c.PROJECT_ROOT) == '/app', c.PROJECT_ROOT"
USER ag

# Prints the usage; docker-compose.yml gives each service its `python -m services.<name> --config ...` command.
CMD ["ag", "--help"]
