# One image for every exo service; the command chooses which (`exo run NAME`).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY exolink ./exolink
COPY services ./services
COPY deploy ./deploy
RUN pip install --no-cache-dir . && rerun analytics disable || true
ENV PYTHONUNBUFFERED=1
ENTRYPOINT ["exo"]
