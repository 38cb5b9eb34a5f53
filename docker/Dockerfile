# raytreed in a container, on PoCL's CPU device (docker/Dockerfile.nvidia
# for NVIDIA GPUs). Every step is a make target that `make test` also runs
# (tests/test_install.sh), so what the image does is tested where Docker is
# not available.
#
#   docker build -f docker/Dockerfile -t raytree .
#   docker run -v raytree-run:/run/raytree raytree
FROM debian:12 AS build
RUN apt-get update && apt-get install -y --no-install-recommends make sudo \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
# Packages, build, install into /out, warm PoCL's kernel cache there.
RUN sh scripts/install-deps.sh \
    && make all \
    && make install DESTDIR=/out PREFIX=/usr \
    && make warm-cache DESTDIR=/out PREFIX=/usr CACHE=/out/var/cache/raytree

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
EXPOSE 7000
HEALTHCHECK --interval=10s --timeout=5s \
    CMD ["raytree-ping", "--socket", "/run/raytree/raytree.sock"]
CMD ["raytreed", "--socket", "/run/raytree/raytree.sock", \
     "--socket-mode", "0666", "--tcp", "0.0.0.0:7000", "--log-level", "info"]
