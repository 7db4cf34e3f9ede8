# Multi-stage build of the IK service: build a wheel, install it into a slim runtime image, run
# ik-service as a non-root user. Build from the repository root:
#   docker build -f docker/Dockerfile -t ik-service .
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service service
COPY clients clients
COPY schemas schemas
RUN pip install --no-cache-dir --upgrade pip wheel \
 && pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim AS runtime
RUN useradd --create-home --uid 10001 ik
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
COPY clients/examples /app/examples
COPY docker/service.toml /etc/ik-service/service.toml
# Registered models live here (service.toml's data_dir); each container gets its own volume, which
# docker compose keeps when it re-creates the container. Mount a named volume to choose it.
RUN mkdir -p /var/lib/ik-service && chown ik:ik /var/lib/ik-service
VOLUME /var/lib/ik-service
USER ik
WORKDIR /home/ik
# numba caches compiled kernels here (writable by the non-root user)
ENV NUMBA_CACHE_DIR=/home/ik/.cache/numba PYTHONUNBUFFERED=1
# Compile the numba kernels (solver and differential-IK tick) into that cache at build time, so a
# new container is ready in seconds instead of compiling for ~15 s on its first start.
RUN python -c "from ik_service.models import load_preset; from ik_service.solver import IKSolver; \
from ik_service.diffik.tick import warmup; IKSolver(load_preset('panda')).warm_up(); warmup()"
EXPOSE 7447
# By default the container LISTENS ON ALL INTERFACES of its network (tcp/0.0.0.0:7447) with NO
# authentication and no access control: anyone who reaches that port may solve, open and steer
# sessions, register models, and publish forged references. Publish the port on loopback only
# (docker run -p 127.0.0.1:7447:7447, as docker/compose.yaml does), or run the secure profile:
# mutual TLS and the router's access control list, certificates and configs mounted read-only at
# /etc/ik-secure (docker/compose.secure.yaml, SECURITY.md), e.g.
#   docker run -v "$PWD/docker/secure/certs:/etc/ik-secure:ro" ik-service \
#       --config /etc/ik-secure/service.json5
# (with a config file, ik-service listens only where the file says; service.json5: nowhere).
ENTRYPOINT ["ik-service", "--service-config", "/etc/ik-service/service.toml"]
CMD ["--listen", "tcp/0.0.0.0:7447"]
