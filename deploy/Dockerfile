# One Dockerfile, one image per service: the build argument SERVICE picks the package extras, so
# an image holds only its service's heavy dependencies (open3d, pinocchio, ompl, ur-rtde).
#
#   docker build -f deploy/Dockerfile --build-arg SERVICE=fusion -t telepick-fusion:0.1.0 .
#
# Everything is pinned: the base image by tag, every Python package by deploy/constraints.txt.
# No certificate or key is ever copied in: they are mounted at run time (compose secrets).
# Works with the classic builder too (the Docker SDK's), so no BuildKit-only syntax here.

ARG PYTHON_IMAGE=python:3.11.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
ARG SERVICE=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/telepick
WORKDIR /src
COPY deploy/constraints.txt deploy/constraints.txt
# README.m[d]: copied when it exists (the package metadata reads it), no error when it does not.
COPY pyproject.toml README.m[d] ./
RUN touch -a README.md
COPY shared shared
COPY services services
RUN case "$SERVICE" in \
      capture|fusion|detector|planner|robot) target=".[$SERVICE]" ;; \
      objectdb|ui|"") target="." ;; \
      *) echo "unknown SERVICE=$SERVICE" >&2; exit 1 ;; \
    esac \
 && /opt/telepick/bin/pip install --constraint deploy/constraints.txt "$target" \
 && /opt/telepick/bin/telepick --help > /dev/null

FROM ${PYTHON_IMAGE}
ARG SERVICE=""
# open3d needs OpenMP and libGL at import time, even headless.
RUN case "$SERVICE" in \
      capture|fusion|detector|robot) \
        apt-get update \
        && apt-get install -y --no-install-recommends libgomp1 libgl1 \
        && rm -rf /var/lib/apt/lists/* ;; \
    esac
RUN groupadd --system --gid 10001 telepick \
 && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/telepick --create-home telepick \
 && mkdir -p /var/lib/telepick/objects /var/lib/telepick/recordings \
 && chown -R 10001:10001 /var/lib/telepick
COPY --from=build /opt/telepick /opt/telepick
ENV PATH=/opt/telepick/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    TELEPICK_SERVICE=${SERVICE} \
    XDG_DATA_HOME=/var/lib/telepick
USER 10001:10001
WORKDIR /var/lib/telepick
# Healthy while the service's liveliness token (telepick/<cell>/health/<service>) is on the bus.
HEALTHCHECK --interval=10s --timeout=8s --start-period=60s --retries=3 CMD ["telepick", "-q", "health"]
ENTRYPOINT ["telepick"]
CMD ["--help"]
