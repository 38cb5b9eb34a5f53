# The daemon and a load-harness service that drives it over the shared
# socket volume. `docker compose -f docker/compose.yaml up`.
services:
  raytreed:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: raytree
    volumes:
      - raytree-run:/run/raytree
    restart: unless-stopped
    # TCP is opt-in and unauthenticated: publish it on loopback only.
    # environment:
    #   RAYTREE_TCP: 0.0.0.0:7000
    # ports:
    #   - "127.0.0.1:7000:7000"

  load:
    image: raytree
    depends_on:
      raytreed:
        condition: service_healthy
    volumes:
      - raytree-run:/run/raytree
    command: ["raytree-load", "--socket", "/run/raytree/raytree.sock",
              "--connections", "8", "--inflight", "4", "--rays", "262144",
              "--duration", "30"]

volumes:
  raytree-run:
