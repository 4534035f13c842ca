# The dcrl image for compose.yaml: every service runs `dcrl <command>` from it.
#
# The defaults need nothing but `docker build .`: a pinned base (Debian bookworm, Python 3.11) so a rebuild gets the
# same system libraries, and CPU-only torch from PyTorch's CPU index. Build arguments, for hosts that reach neither
# (scripts/compose-check.sh uses them):
#   BASE_IMAGE       the base image. A bare Debian bookworm works too (debootstrap, then `docker import`): python3
#                    and its venv module then come from its apt.
#   TORCH_INDEX_URL  the index torch comes from (default PyTorch's CPU index).
#   PIP_INDEX_URL, PIP_EXTRA_INDEX_URL   pip's own variables, for every other package (default PyPI).
#   WHEELS_IMAGE     an image whose / holds wheels that pip takes first (--find-links), e.g. a CPU torch wheel on
#                    the host's disk: `tar -C DIR -c . | docker import - dcrl-wheels:local`. With buildx,
#                    `--build-context wheels=DIR` does the same.
# The build secret pip_cert is a CA bundle for pip (PIP_CERT), where a proxy inspects TLS:
#   docker build --secret id=pip_cert,src=/etc/ssl/certs/ca-certificates.crt .
# The wheels and the secret are mounted for the installs only: neither lands in the image. The mounts need BuildKit:
# the default builder of Docker 23+ and of `docker compose`; on Docker 20.10, DOCKER_BUILDKIT=1 docker build.
ARG BASE_IMAGE=python:3.11.11-slim-bookworm
ARG WHEELS_IMAGE=scratch

FROM ${WHEELS_IMAGE} AS wheels

FROM ${BASE_IMAGE}
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_INDEX_URL
ARG PIP_EXTRA_INDEX_URL
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1
WORKDIR /opt/dcrl
# dcrl goes into a virtual environment at /opt/venv, on either base (Debian's own python3 refuses a system-wide pip).
RUN if ! python3 -c "import ensurepip" 2>/dev/null; then \
        apt-get update && apt-get install -y --no-install-recommends python3 python3-venv \
        && rm -rf /var/lib/apt/lists/*; \
    fi \
    && python3 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# CPU-only torch first: the public index's Linux wheels pull the CUDA libraries (several GB).
# A GPU learner image would skip this line and take the default CUDA build.
RUN --mount=type=bind,from=wheels,target=/tmp/wheels \
    --mount=type=secret,id=pip_cert,target=/run/secrets/pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && pip install --find-links /tmp/wheels "torch==2.13.0" --index-url "$TORCH_INDEX_URL"
# Then the dependencies, from pyproject.toml alone: a change to the code or the README rebuilds only the last step.
COPY pyproject.toml ./
RUN --mount=type=bind,from=wheels,target=/tmp/wheels \
    --mount=type=secret,id=pip_cert,target=/run/secrets/pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && python -c "import tomllib; print(*tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies'], sep='\n')" \
        >/tmp/requirements.txt \
    && pip install --find-links /tmp/wheels -r /tmp/requirements.txt \
    && rm /tmp/requirements.txt
COPY README.md ./
COPY dcrl ./dcrl
COPY services ./services
COPY protocol ./protocol
RUN --mount=type=secret,id=pip_cert,target=/run/secrets/pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && pip install --no-deps . \
    && rm -rf build *.egg-info \
    && useradd --create-home --uid 1000 dcrl \
    && mkdir -p /runs /opt/dcrl/runs \
    && chown dcrl:dcrl /runs /opt/dcrl/runs
USER dcrl
ENTRYPOINT ["dcrl"]
