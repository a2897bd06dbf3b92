# Part Printer's print server: `docker compose -f docker/compose.yaml up` (build context: the repo).
FROM python:3.11-slim

# The same install as the README: pip installs the project from pyproject.toml.
WORKDIR /opt/partprinter
COPY pyproject.toml README.md ./
COPY printserver ./printserver
COPY clients ./clients
COPY gcode ./gcode
COPY LICENSE ./
# The user has no home: matplotlib (the simulate plots) keeps its cache here instead. numba keeps
# its compiled kernels where the server's user may write (it does not use a cache it cannot
# write), compiled here once: else every worker and helper would compile them at its start.
ENV MPLCONFIGDIR=/tmp/matplotlib NUMBA_CACHE_DIR=/opt/partprinter/numba PYTHONUNBUFFERED=1
RUN pip install --no-cache-dir . \
 && useradd --system --uid 10001 --no-create-home --home-dir /nonexistent printer \
 && install -d -o printer -g printer /var/spool/partprinter \
 && python -m printserver.kernels \
 && chown -R printer:printer /opt/partprinter/numba

# The spool database (jobs, history, printer state) lives on a volume and survives the container.
VOLUME /var/spool/partprinter
USER printer
WORKDIR /var/spool/partprinter
EXPOSE 8600

# Inside a container the server must listen on every interface to be reachable through the
# published port: give it tokens (PRINTSERVER_TOKENS), or publish the port on 127.0.0.1 only.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
  CMD ["python", "-c", "import httpx, sys; sys.exit(httpx.get('http://127.0.0.1:8600/printers', timeout=4).status_code != 200)"]
CMD ["printserver", "serve", "--host", "0.0.0.0", "--port", "8600", "--data", "/var/spool/partprinter"]
