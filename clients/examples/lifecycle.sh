#!/usr/bin/env bash
# A whole job life cycle with curl. Needs bash, curl and python3 (its standard library only, to
# read fields out of the JSON answers). Stops at the first failure.
set -euo pipefail

S=${PRINTSERVER_URL:-http://127.0.0.1:8600}
AUTH="Authorization: Bearer ${PRINTSERVER_TOKEN:-}"   # needed only when the server has tokens
JSON="Content-Type: application/json"

field() { python3 -c 'import json, sys; print(json.load(sys.stdin)[sys.argv[1]])' "$1"; }

# Follow job $1 until its state is one of $2 (a |-separated list), printing it at every change
# (the websocket, "${S/http/ws}/ws" with websocat, shows the same as live frames).
wait_for() {
  local last="" job state
  for _ in $(seq 1200); do
    job=$(curl -sS --fail-with-body "$S/jobs/$1")
    state=$(printf '%s' "$job" | field state)
    if [ "$state" != "$last" ]; then printf '%s\n' "$job"; last=$state; fi
    case "|$2|" in *"|$state|"*) return 0 ;; esac
    sleep 0.05
  done
  echo "job $1 did not become $2 within 60 s (it is $last)" >&2
  return 1
}

# The printers, and one of them in full (state, joint limits, position, override).
curl -sS --fail-with-body -w '\n' "$S/printers"
curl -sS --fail-with-body -w '\n' "$S/printers/cartesian"

# A job document: a 20 mm square on the cartesian printer at 20 mm/s.
cat > square.json <<'JOB'
{"name": "square", "printer": "cartesian", "feed": 20.0,
 "moves": [{"type": "line", "to": [20.0, 0.0, 0.0]}, {"type": "line", "to": [20.0, 20.0, 0.0]},
           {"type": "line", "to": [0.0, 20.0, 0.0]}, {"type": "line", "to": [0.0, 0.0, 0.0]}]}
JOB

# Validate-Job: check and dry-run it without queueing; the answer is the simulate report.
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs?validate=true" -H "$AUTH" -H "$JSON" --data @square.json

# Submit it held (it waits until released); keep its id.
ID=$(curl -sS --fail-with-body -X POST "$S/jobs?hold=true" -H "$AUTH" -H "$JSON" --data @square.json | field id)

# The queue: every held job of that printer, then the job itself.
curl -sS --fail-with-body -w '\n' "$S/jobs?state=held&printer=cartesian"
curl -sS --fail-with-body -w '\n' "$S/jobs/$ID"

# Half speed for the operator's feed override (0 to 2), then release the job.
curl -sS --fail-with-body -w '\n' -X PUT "$S/printers/cartesian/override" -H "$AUTH" -H "$JSON" -d '{"feed": 0.5}'
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID/release" -H "$AUTH"

# Once it runs, pause it (feed hold: it decelerates and holds, stopped), then resume it.
wait_for "$ID" processing
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID/pause" -H "$AUTH"
wait_for "$ID" stopped
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID/resume" -H "$AUTH"

# Follow it to its end.
wait_for "$ID" "completed|canceled|aborted"

# Back to full speed. While the printer is paused no job starts: a second job stays pending;
# hold it, release it, cancel it, then resume the printer.
curl -sS --fail-with-body -w '\n' -X PUT "$S/printers/cartesian/override" -H "$AUTH" -H "$JSON" -d '{"feed": 1.0}'
curl -sS --fail-with-body -w '\n' -X POST "$S/printers/cartesian/pause" -H "$AUTH"
ID2=$(curl -sS --fail-with-body -X POST "$S/jobs" -H "$AUTH" -H "$JSON" --data @square.json | field id)
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID2/hold" -H "$AUTH"
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID2/release" -H "$AUTH"
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID2/cancel" -H "$AUTH"
curl -sS --fail-with-body -w '\n' -X POST "$S/printers/cartesian/resume" -H "$AUTH"

# Ended jobs stay in the history until deleted; the first job's history tells its whole life.
curl -sS --fail-with-body -w '\n' "$S/jobs?state=completed,canceled"
curl -sS --fail-with-body -w '\n' "$S/jobs/$ID/history"
curl -sS --fail-with-body -w '\n' -X DELETE "$S/jobs/$ID2" -H "$AUTH"
