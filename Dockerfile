# The dcrl image for compose.yaml: every service runs `dcrl <command>` from it.
FROM python:3.11-slim
WORKDIR /opt/dcrl
COPY pyproject.toml README.md ./
COPY dcrl ./dcrl
COPY services ./services
COPY protocol ./protocol
# torch < 2.14 from the CPU wheel index keeps the image small; a GPU learner image would take the CUDA build instead.
RUN pip install --no-cache-dir . && useradd --create-home dcrl
USER dcrl
ENTRYPOINT ["dcrl"]
