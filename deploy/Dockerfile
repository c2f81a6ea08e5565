# One image for every exo service; the command chooses which (`exo run NAME`).
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY exolink ./exolink
COPY gaitsim ./gaitsim
COPY services ./services
COPY offline ./offline
COPY deploy ./deploy
# A failed install fails the build; nothing is hidden behind `|| true`.
RUN pip install --no-cache-dir .
# The services run as an unprivileged user. Real-time scheduling then needs the
# capability, not root: `cap_add: [SYS_NICE]` in compose (docs/torque.md, "Host setup").
RUN useradd --system --create-home --uid 10001 exo
USER exo
# rerun's telemetry is off for that user, before any service could start a viewer.
RUN rerun analytics disable
ENV PYTHONUNBUFFERED=1 RERUN_ANALYTICS=false
ENTRYPOINT ["exo"]
