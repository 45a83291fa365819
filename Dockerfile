# Placeholder until the hardening issue: a CPU image with the runtime dependencies only.
# The Jetson (L4T/JetPack) target comes with that issue.
FROM python:3.11-slim AS cpu
WORKDIR /app
COPY pyproject.toml README.md ./
COPY edge_buffet ./edge_buffet
RUN pip install --no-cache-dir . && useradd --create-home buffet
USER buffet
ENTRYPOINT ["edge-buffet"]
