S=${PRINTSERVER_URL:-http://127.0.0.1:8600}
AUTH="Authorization: Bearer ${PRINTSERVER_TOKEN:-}"   # needed only when the server has tokens
JSON="Content-Type: application/json"

# The printers, and one of them in full (state, joint limits, position, override).
curl -sS --fail-with-body -w '\n' "$S/printers"
curl -sS --fail-with-body -w '\n' "$S/printers/cartesian"

# A job document: a 10 mm square on the cartesian printer at 50 mm/s.
cat > square.json <<'EOF'
{"name": "square", "printer": "cartesian", "feed": 50.0,
 "moves": [{"type": "line", "to": [10.0, 0.0, 0.0]}, {"type": "line", "to": [10.0, 10.0, 0.0]},
           {"type": "line", "to": [0.0, 10.0, 0.0]}, {"type": "line", "to": [0.0, 0.0, 0.0]}]}
EOF

# Validate-Job: check and dry-run it without queueing; the answer is the simulate report.
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs?validate=true" -H "$AUTH" -H "$JSON" --data @square.json

# Submit it held (it waits until released); keep its id.
ID=$(curl -sS --fail-with-body -X POST "$S/jobs?hold=true" -H "$AUTH" -H "$JSON" --data @square.json \
     | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')

# The queue: every held job of that printer, then the job itself.
curl -sS --fail-with-body -w '\n' "$S/jobs?state=held&printer=cartesian"
curl -sS --fail-with-body -w '\n' "$S/jobs/$ID"

# Half speed for the operator's feed override (0 to 2), then release the job.
curl -sS --fail-with-body -w '\n' -X PUT "$S/printers/cartesian/override" -H "$AUTH" -H "$JSON" -d '{"feed": 0.5}'
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID/release" -H "$AUTH"

# Watch it on the websocket until it ends (websocat "${S/http/ws}/ws" shows the same frames):
# every frame is printed; the snapshot on connect already tells when the job has ended before.
python3 -c 'import json, sys; from websockets.sync.client import connect; j = int(sys.argv[2]); any(print(m, flush=True) or (f := json.loads(m))["type"] == "snapshot" and all(x["id"] != j for x in f["jobs"]) or f["type"] == "job" and f["job"]["id"] == j and f["job"]["state"] in ("completed", "canceled", "aborted") for m in connect(sys.argv[1]))' "${S/http/ws}/ws?token=${PRINTSERVER_TOKEN:-}" "$ID"
curl -sS --fail-with-body -w '\n' "$S/jobs/$ID"

# Back to full speed. While the printer is paused no job starts: a second job stays pending;
# hold it, release it, cancel it, then resume the printer.
curl -sS --fail-with-body -w '\n' -X PUT "$S/printers/cartesian/override" -H "$AUTH" -H "$JSON" -d '{"feed": 1.0}'
curl -sS --fail-with-body -w '\n' -X POST "$S/printers/cartesian/pause" -H "$AUTH"
ID2=$(curl -sS --fail-with-body -X POST "$S/jobs" -H "$AUTH" -H "$JSON" --data @square.json \
      | python3 -c 'import json, sys; print(json.load(sys.stdin)["id"])')
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID2/hold" -H "$AUTH"
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID2/release" -H "$AUTH"
curl -sS --fail-with-body -w '\n' -X POST "$S/jobs/$ID2/cancel" -H "$AUTH"
curl -sS --fail-with-body -w '\n' -X POST "$S/printers/cartesian/resume" -H "$AUTH"

# Ended jobs stay in the history until deleted.
curl -sS --fail-with-body -w '\n' "$S/jobs?state=completed,canceled"
curl -sS --fail-with-body -w '\n' -X DELETE "$S/jobs/$ID2" -H "$AUTH"
