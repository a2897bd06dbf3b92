"""The fleet: print servers of several hosts behind one MQTT broker (issue 17).

`printserver serve --mqtt mqtt://HOST:PORT --site NAME` connects the server to a broker (Debian's
mosquitto in the tests; MQTT v5, for shared subscriptions and response topics). Every topic
begins with `partprinter/v1/`:

    <site>/online                  true while the server runs; the last will sets false (retained)
    <site>/<printer>/status        the printer resource + "site", "pools"; on each change, at
                                   most 5 times a second (retained)
    <site>/<printer>/job           the printer's current job resource, or its last one (retained)
    <site>/<printer>/events        the websocket's event frames (not retained)
    <site>/<printer>/cmd           commands to the printer, each with an operator token
    dispatch/<pool>                jobs for the first free printer of a pool (shared subscription)
    jobs/<key>                     a dispatched job: its resource + "site", "key" (retained), or
                                   {"key", "error", ...}

`protocol` holds the topic names and the payloads, `ledger` the dispatch keys this server has
taken, `node` the server's side. The HTTP API is untouched by all of it: without `--mqtt` the
server is what it was.
"""
