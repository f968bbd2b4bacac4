# formation-sitl: one image for every role (vehicle, agent, clock, gcs, sim, plot).
#   docker build -f docker/Dockerfile -t formation-sitl:latest .
#   docker run --rm formation-sitl:latest sim /app/scenarios/paper.toml --out /tmp/run
# Built from the repository root (docker-compose.yml sets context: ..).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /app
COPY pyproject.toml formation_sitl_cli.py ./
COPY formation_core ./formation_core
COPY wire ./wire
COPY clock ./clock
COPY vehicle_sim ./vehicle_sim
COPY onboard ./onboard
COPY gcs ./gcs
COPY launcher ./launcher
COPY scenarios ./scenarios
RUN pip install . && formation-sitl gcs --check --scenario /app/scenarios/paper.toml

# 14550/udp vehicles -> ground station, 14551/udp ground-station relay, 14540+/udp agents
EXPOSE 14550/udp 14551/udp
ENTRYPOINT ["formation-sitl"]
CMD ["--help"]
