# raytreed in a container, on PoCL's CPU device (docker/Dockerfile.nvidia
# for NVIDIA GPUs). Every step is a make target that `make test` also runs
# (tests/test_install.sh); `make test-docker` builds and runs the image
# itself (tests/test_docker.sh; with buildah where Docker is not available,
# which keeps the HEALTHCHECK only with --format docker).
#
#   docker build -f docker/Dockerfile -t raytree .
#   docker run -v raytree-run:/run/raytree raytree
#
# Clients connect to the socket in the volume. TCP is opt-in, and carries no
# authentication: give RAYTREE_TCP and publish the port on loopback only
# (or on a network you trust), never on 0.0.0.0 of the host:
#
#   docker run -v raytree-run:/run/raytree -e RAYTREE_TCP=0.0.0.0:7000 \
#       -p 127.0.0.1:7000:7000 raytree
FROM debian:12 AS build
RUN apt-get update && apt-get install -y --no-install-recommends make sudo \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
# The packages in a layer of their own, cached while the sources change
# (docker/Dockerfile.nvidia shares it, and the next step too).
COPY scripts/install-deps.sh scripts/
RUN sh scripts/install-deps.sh
COPY . .
# Build, install into /out, warm PoCL's kernel cache there.
RUN make -j"$(nproc)" all && make install DESTDIR=/out PREFIX=/usr
RUN make warm-cache DESTDIR=/out PREFIX=/usr CACHE=/out/var/cache/raytree

FROM debian:12
# The runtime packages: tests/test_install.sh checks that they provide
# every shared library the installed daemon needs.
COPY docker/runtime-packages.txt /tmp/
RUN apt-get update && apt-get install -y --no-install-recommends \
        $(cat /tmp/runtime-packages.txt) \
    && rm -rf /var/lib/apt/lists/* /tmp/runtime-packages.txt \
    && useradd --system --home /nonexistent raytree \
    && mkdir -p /run/raytree /var/cache/raytree
COPY --from=build /out/ /
RUN chown -R raytree:raytree /run/raytree /var/cache/raytree
USER raytree
ENV POCL_CACHE_DIR=/var/cache/raytree
VOLUME /run/raytree
# Only with RAYTREE_TCP set (see above).
EXPOSE 7000
HEALTHCHECK --interval=10s --timeout=5s \
    CMD ["raytree-ping", "--socket", "/run/raytree/raytree.sock", "--timeout", "3"]
# exec: raytreed is PID 1 and gets docker stop's SIGTERM itself.
CMD ["sh", "-c", "exec raytreed --socket /run/raytree/raytree.sock --socket-mode 0666 --log-level info ${RAYTREE_TCP:+--tcp \"$RAYTREE_TCP\"}"]
