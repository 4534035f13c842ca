# The dcrl image for compose.yaml: every service runs `dcrl <command>` from it.
# A pinned base (Debian bookworm, Python 3.11) so a rebuild gets the same system libraries.
FROM python:3.11.11-slim-bookworm
WORKDIR /opt/dcrl
# CPU-only torch from PyTorch's CPU index first: the public index's Linux wheels pull the CUDA libraries (several GB).
# A GPU learner image would skip this line and take the default CUDA build.
RUN pip install --no-cache-dir "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY dcrl ./dcrl
COPY services ./services
COPY protocol ./protocol
RUN pip install --no-cache-dir . \
    && useradd --create-home --uid 1000 dcrl \
    && mkdir -p /runs /opt/dcrl/runs \
    && chown dcrl:dcrl /runs /opt/dcrl/runs
USER dcrl
ENTRYPOINT ["dcrl"]
