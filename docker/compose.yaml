# docker compose -f docker/compose.yaml up --build
# PRINTSERVER_TOKENS="operator:SECRET1,viewer:SECRET2" must be set: the server listens on every
# interface of the container, so every request that moves a machine needs an operator's token.
name: partprinter
services:
  printserver:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    image: partprinter:0.1.0
    environment:
      PRINTSERVER_TOKENS: ${PRINTSERVER_TOKENS:?set PRINTSERVER_TOKENS=operator:SECRET1,viewer:SECRET2}
    ports:
      - "127.0.0.1:8600:8600"
    volumes:
      - spool:/var/spool/partprinter
    healthcheck:
      test: ["CMD", "python", "-c", "import httpx, sys; sys.exit(httpx.get('http://127.0.0.1:8600/printers', timeout=4).status_code != 200)"]
      interval: 15s
      timeout: 5s
      start_period: 30s
      retries: 3
    restart: unless-stopped
    # A worker per printer; SIGTERM lets the server stop them and close the spool cleanly.
    stop_grace_period: 20s

volumes:
  spool:
