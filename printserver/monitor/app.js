// The Part Printer monitor: the queues of every printer with their controls, and live plots of
// the selected printer's job from the frames of WS /ws (printserver/api/routers/ws.py).
// No build step: plain browser JavaScript and the vendored uPlot.
"use strict";
(() => {
  const TOKEN_KEY = "partprinter.token";
  const MAX_POINTS = 15000;     // per plotted series: five minutes of 50 Hz progress frames
  const ENDED_KEPT = 15;        // ended jobs listed per printer
  const HISTORY_KEPT = 50;      // ended jobs in the history panel
  const EVENTS_KEPT = 100;
  const PATH_POINTS = 2000;
  const ENDED = new Set(["completed", "canceled", "aborted"]);
  const COLORS = ["#0b6bcb", "#d9480f", "#2b8a3e", "#7048e8", "#c2255c", "#087f8c"];

  const $ = (sel) => document.querySelector(sel);
  const state = {
    printers: new Map(),      // name -> printer resource
    jobs: new Map(),          // id -> job resource
    history: new Map(),       // id -> ended job resource, for the history panel
    rates: new Map(),         // job id -> {t0, p0, t, p}: wall clock and progress, for the ETA
    pulses: new Map(),        // job id -> its limiter engagements: {n, slow, low, s, printer}
    selected: null,
    live: null,               // the selected printer's job being plotted
    ws: null,
    synced: false,
    retry: 0,
    dirty: false,
  };

  // --- token and HTTP ----------------------------------------------------------------------

  const token = () => localStorage.getItem(TOKEN_KEY) || "";
  $("#token").value = token();
  $("#token-form").addEventListener("submit", (e) => {
    e.preventDefault();
    localStorage.setItem(TOKEN_KEY, $("#token").value.trim());
    toast(token() ? "token saved" : "token cleared");
    reconnect();
  });

  async function api(method, path, body, contentType = "application/json") {
    const headers = {};
    if (token()) headers.Authorization = `Bearer ${token()}`;
    let payload;
    if (body !== undefined) {
      headers["Content-Type"] = contentType;
      payload = typeof body === "string" ? body : JSON.stringify(body);
    }
    const r = await fetch(path, { method, headers, body: payload });
    const text = await r.text();
    let data = null;
    try { data = text ? JSON.parse(text) : null; } catch { data = { detail: text }; }
    if (!r.ok) throw new Error(`${r.status}: ${(data && data.detail) || r.statusText}`);
    return data;
  }

  async function act(method, path, body) {
    try {
      const out = await api(method, path, body);
      clearError();
      return out;
    } catch (e) { toast(e.message, true); return null; }
  }

  // An error notice is about the last action: a later one that succeeds takes it down.
  function clearError() {
    const el = $("#toast");
    if (el.className === "error") el.hidden = true;
  }

  let toastTimer = null;
  function toast(text, error = false) {
    const el = $("#toast");
    el.textContent = text;
    el.className = error ? "error" : "";
    el.hidden = false;
    clearTimeout(toastTimer);
    toastTimer = setTimeout(() => { el.hidden = true; }, error ? 8000 : 3000);
  }

  // --- the live connection -----------------------------------------------------------------

  function connect() {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const query = token() ? `?token=${encodeURIComponent(token())}` : "";
    const ws = new WebSocket(`${proto}//${location.host}/ws${query}`);
    state.ws = ws;
    state.synced = false;       // until this connection's snapshot
    ws.onopen = () => setConn(false, "connecting");
    ws.onmessage = (m) => onFrame(JSON.parse(m.data));
    ws.onclose = (e) => {
      if (state.ws !== ws) return;       // replaced by reconnect()
      setConn(false, e.code === 4401 ? `no access: ${e.reason}` : "offline, reconnecting");
      if (e.code === 4401) return;       // a new token reconnects
      setTimeout(connect, Math.min(10000, 500 * 2 ** state.retry++));
    };
  }

  function reconnect() {
    const old = state.ws;
    state.ws = null;
    if (old) old.close();
    connect();
  }

  function setConn(up, text) {
    const el = $("#conn");
    el.className = `conn ${up ? "up" : "down"}`;
    el.textContent = text;
  }

  function onFrame(f) {
    switch (f.type) {
      case "snapshot": onSnapshot(f); break;
      case "job": onJob(f.job); break;
      case "printer":
        state.printers.set(f.printer, f.resource);
        renderPrinter(f.printer);
        break;
      case "progress": onProgress(f); break;
      case "event": addEvent(f); break;
      case "error":
        if (!state.synced) setConn(false, "no access: enter a token");
        toast(f.detail, true);
        break;
    }
  }

  function onSnapshot(f) {
    loadHistory();
    state.retry = 0;
    state.synced = true;
    setConn(true, "live");
    state.printers = new Map(f.printers.map((p) => [p.name, p]));
    for (const [id, j] of state.jobs) if (!ENDED.has(j.state)) state.jobs.delete(id);
    for (const j of f.jobs) state.jobs.set(j.id, j);
    const select = $("#job-printer");
    select.length = 1;
    for (const name of state.printers.keys()) select.add(new Option(name, name));
    $("#printers").replaceChildren();
    for (const name of state.printers.keys()) renderPrinter(name);
    if (!state.printers.has(state.selected)) {
      const busy = f.printers.find((p) => p.state === "processing");
      selectPrinter((busy || f.printers[0] || {}).name || null);
    }
  }

  function onJob(job) {
    state.jobs.set(job.id, job);
    if (ENDED.has(job.state)) { state.history.set(job.id, job); renderHistory(); }
    if (state.live && state.live.job === job.id) state.dirty = true;
    const ended = [...state.jobs.values()].filter((j) => j.printer === job.printer && ENDED.has(j.state))
      .sort((a, b) => b.id - a.id);
    for (const j of ended.slice(ENDED_KEPT)) {
      state.jobs.delete(j.id);
      state.rates.delete(j.id);
      state.pulses.delete(j.id);
    }
    renderPrinter(job.printer);
  }

  // --- the history of ended jobs -----------------------------------------------------------

  // The snapshot has only the jobs that have not ended: the ended ones come from GET /jobs, on
  // every (re)connection, and then from job frames.
  async function loadHistory() {
    try {
      const ended = await api("GET", "/jobs?state=completed,canceled,aborted");
      state.history = new Map(ended.slice(-HISTORY_KEPT).map((j) => [j.id, j]));
      renderHistory();
    } catch (e) { toast(`history: ${e.message}`, true); }
  }

  function duration(j) {
    if (!j.started_at || !j.ended_at) return "";
    return fmtT((Date.parse(j.ended_at) - Date.parse(j.started_at)) / 1000);
  }

  function renderHistory() {
    const jobs = [...state.history.values()].sort((a, b) => Date.parse(b.ended_at) - Date.parse(a.ended_at) || b.id - a.id)
      .slice(0, HISTORY_KEPT);
    $("#history tbody").innerHTML = jobs.map((j) => `
      <tr id="history-${j.id}" data-state="${j.state}">
        <td>${j.id} ${esc(j.name)}</td><td>${esc(j.printer)}</td>
        <td><span class="badge ${j.state}">${j.state}</span></td>
        <td class="duration">${duration(j)}</td>
        <td class="ops"><button data-rerun="${j.id}" title="submit its document again">re-run</button>
          ${j.report ? `<a class="report" download="job-${j.id}-report.json" href="data:application/json,${
            enc(JSON.stringify(j.report, null, 1))}">report</a>` : ""}
          <a class="document" download="job-${j.id}.json" href="/jobs/${j.id}/document">document</a>
          ${j.started_at ? `<a class="trace" download="job-${j.id}-trace.csv" href="/jobs/${j.id}/trace"
            title="its run on the machine, one row per step (CSV)">trace</a>` : ""}</td>
      </tr>
      <tr class="reason-row"><td class="reason" colspan="5">${esc(j.state_reason || "")}</td></tr>`).join("");
  }

  $("#history").addEventListener("click", async (e) => {
    const b = e.target.closest("button[data-rerun]");
    if (!b) return;
    const old = state.history.get(Number(b.dataset.rerun));
    try {
      const doc = await api("GET", `/jobs/${old.id}/document`);
      const job = await api("POST", `/jobs?printer=${enc(old.printer)}`, doc);
      toast(`job ${job.id} ${job.name} queued on ${job.printer} (a re-run of job ${old.id})`);
      if (!state.jobs.has(job.id)) state.jobs.set(job.id, job);
      renderPrinter(job.printer);
    } catch (err) {
      toast(`not re-run: ${err.message}`, true);
    }
  });

  // --- printers and their queues -----------------------------------------------------------

  function card(name) {
    let el = document.getElementById(`printer-${name}`);
    if (el) return el;
    el = document.createElement("section");
    el.id = `printer-${name}`;
    el.className = "panel printer";
    el.dataset.printer = name;
    el.innerHTML = `
      <div class="head"><h3></h3><span class="badge"></span><span class="hint driver"></span></div>
      <div class="reason"></div>
      <div class="controls">
        <button data-op="pause-printer">Pause printer</button>
        <button data-op="resume-printer">Resume printer</button>
        <label title="the operator's feed override">Feed <input type="range" min="0" max="2" step="0.05"
          class="override"> <output></output></label>
        <button class="danger" data-op="estop" title="quick-stop the drives">Emergency stop</button>
      </div>
      <table><thead><tr><th>Job</th><th>State</th><th>Progress</th><th>ETA</th><th>Prio</th><th></th></tr></thead>
      <tbody></tbody></table>`;
    el.querySelector("h3").textContent = name;
    el.querySelector(".head").addEventListener("click", () => selectPrinter(name));
    const slider = el.querySelector(".override");
    slider.addEventListener("input", () => { el.querySelector("output").textContent = fmtOverride(slider.value); });
    slider.addEventListener("change", () => act("PUT", `/printers/${enc(name)}/override`, { feed: Number(slider.value) }));
    el.addEventListener("click", onControl);
    $("#printers").append(el);
    return el;
  }

  function onControl(e) {
    const b = e.target.closest("button[data-op]");
    if (!b) return;
    const name = e.currentTarget.dataset.printer;
    const op = b.dataset.op;
    if (op === "pause-printer") act("POST", `/printers/${enc(name)}/pause`);
    else if (op === "resume-printer") act("POST", `/printers/${enc(name)}/resume`);
    else if (op === "estop") act("POST", `/printers/${enc(name)}/estop`);
    else if (op === "cancel-reset") cancelAndReset(b.dataset.job, name);
    else act("POST", `/jobs/${b.dataset.job}/${op}`);
  }

  // A job stopped by a limit or a fault cannot be resumed: cancel it, then resume (reset) the printer.
  async function cancelAndReset(jobId, printer) {
    if (await act("POST", `/jobs/${jobId}/cancel`) === null) return;
    if (await act("POST", `/printers/${enc(printer)}/resume`) !== null) toast(`job ${jobId} canceled, ${printer} reset`);
  }

  // A stopped job the operator (or a program stop) paused can go on; one a fault stopped cannot.
  function jobOps(j) {
    if (j.state === "stopped" && !/^(paused|pausing|resuming)/.test(j.state_reason || "")) return ["cancel-reset"];
    return JOB_OPS[j.state] || [];
  }
  const OP_LABELS = { "cancel-reset": "cancel and reset" };

  const JOB_OPS = {
    pending: ["hold", "cancel"], held: ["release", "cancel"], processing: ["pause", "cancel"],
    stopped: ["resume", "cancel"],
  };
  const ORDER = { processing: 0, stopped: 0, pending: 1, held: 2 };

  function renderPrinter(name) {
    const p = state.printers.get(name);
    if (!p) return;
    const el = card(name);
    el.classList.toggle("selected", name === state.selected);
    const badge = el.querySelector(".badge");
    badge.className = `badge ${p.state}`;
    badge.textContent = p.state;
    el.querySelector(".driver").textContent = `${p.driver}, ${p.joints.length} joints`;
    el.querySelector(".reason").textContent = p.state_reason || "";
    const slider = el.querySelector(".override");
    if (document.activeElement !== slider) {
      slider.value = p.override.operator;
      el.querySelector("output").textContent = fmtOverride(p.override.operator);
    }
    const jobs = [...state.jobs.values()].filter((j) => j.printer === name).sort((a, b) => {
      const oa = ORDER[a.state] ?? 3, ob = ORDER[b.state] ?? 3;
      if (oa !== ob) return oa - ob;
      if (oa === 1) return b.priority - a.priority || a.id - b.id;
      return b.id - a.id;
    });
    el.querySelector("tbody").innerHTML = jobs.map((j) => `
      <tr id="job-${j.id}" data-state="${j.state}">
        <td title="${esc(j.state_reason || "")}">${j.id} ${esc(j.name)}</td>
        <td><span class="badge ${j.state}">${j.state}</span></td>
        <td><span class="bar"><i style="width:${(100 * j.progress).toFixed(1)}%"></i></span>
            <span class="pct">${(100 * j.progress).toFixed(0)}%</span></td>
        <td class="eta">${eta(j)}</td>
        <td>${j.priority}</td>
        <td class="ops">${jobOps(j).map((op) =>
          `<button data-op="${op}" data-job="${j.id}">${OP_LABELS[op] || op}</button>`).join(" ")}</td>
      </tr>`).join("");
  }

  function updateRow(job) {
    const row = document.getElementById(`job-${job.id}`);
    if (!row) return;
    row.querySelector(".bar > i").style.width = `${(100 * job.progress).toFixed(1)}%`;
    row.querySelector(".pct").textContent = `${(100 * job.progress).toFixed(0)}%`;
    row.querySelector(".eta").textContent = eta(job);
  }

  // The time left: measured from the progress made since the monitor saw the job start moving,
  // until there is enough of it, the dry run's duration.
  function eta(job) {
    const planned = job.report && job.report.duration_s;
    if (ENDED.has(job.state)) return "";
    if (job.state === "pending" || job.state === "held") return planned ? `≈ ${fmtT(planned)}` : "";
    if (job.state === "stopped") return "stopped";
    const r = state.rates.get(job.id);
    if (r && r.p - r.p0 > 0.02 && r.t > r.t0) return fmtT((1 - r.p) * (r.t - r.t0) / (r.p - r.p0));
    return planned ? fmtT(planned * (1 - job.progress)) : "";
  }

  // --- progress frames ---------------------------------------------------------------------

  function onProgress(f) {
    const job = state.jobs.get(f.job);
    if (job) {
      job.progress = f.progress;
      job.state = f.state;
      const now = performance.now() / 1000;
      const r = state.rates.get(f.job);
      if (!r || f.state !== "processing") state.rates.set(f.job, { t0: now, p0: f.progress, t: now, p: f.progress });
      else { r.t = now; r.p = f.progress; }
      updateRow(job);
    }
    if (f.printer !== state.selected) {
      // The live panel follows the printer that works, unless the one shown works too.
      const shown = state.printers.get(state.selected);
      if (shown && shown.state === "processing") return;
      selectPrinter(f.printer);
    }
    if (!state.live || state.live.job !== f.job) startLive(f.job);
    const L = state.live;
    const t = f.t ?? (performance.now() / 1000 - L.wall0);
    L.speed[0].push(t); L.speed[1].push(f.set_speed); L.speed[2].push(f.speed);
    L.override[0].push(t); L.override[1].push(f.override.operator); L.override[2].push(f.override.limiter);
    f.joints.forEach((q, i) => {
      const J = L.joints[i];
      if (!J) return;
      J.q[0].push(t); J.q[1].push(q);
      J.v[0].push(t); J.v[1].push(f.joint_v ? f.joint_v[i] : null);
      J.a[0].push(t); J.a[1].push(f.joint_a ? f.joint_a[i] : null);
    });
    L.s = f.s;
    L.position = f.position || null;
    L.figures = f;
    if (L.speed[0].length > MAX_POINTS) trimLive(L);
    state.dirty = true;
  }

  function trimLive(L) {
    const n = Math.floor(MAX_POINTS / 10);
    for (const d of [L.speed, L.override, ...L.joints.flatMap((J) => [J.q, J.v, J.a])]) for (const a of d) a.splice(0, n);
  }

  // --- the selected printer's live view ----------------------------------------------------

  const plots = { speed: null, override: null, joints: [] };

  function selectPrinter(name) {
    state.selected = name;
    state.live = null;
    for (const el of document.querySelectorAll(".printer")) el.classList.toggle("selected", el.dataset.printer === name);
    $("#live-title").textContent = name || "no printer selected";
    $("#readout tbody.joints").replaceChildren();
    for (const td of document.querySelectorAll("#readout td[data-axis]")) td.textContent = "–";
    buildPlots();
    state.dirty = true;
  }

  function startLive(jobId) {
    const p = state.printers.get(state.selected);
    const n = p ? p.joints.length : 0;
    const series = (k) => Array.from({ length: k }, () => []);
    state.live = {
      job: jobId, wall0: performance.now() / 1000, s: 0, position: null, path: null, figures: null,
      speed: series(3), override: series(3),
      joints: Array.from({ length: n }, () => ({ q: series(2), v: series(2), a: series(2) })),
    };
    const job = state.jobs.get(jobId);
    $("#live-title").textContent = `${state.selected}: job ${jobId}${job ? ` ${job.name}` : ""}`;
    api("GET", `/jobs/${jobId}/path?points=${PATH_POINTS}`).then((path) => {
      if (state.live && state.live.job === jobId) { state.live.path = path; state.dirty = true; }
    }).catch((e) => toast(`path of job ${jobId}: ${e.message}`, true));
  }

  function plotWidth(el) { return Math.max(200, el.clientWidth - 4); }

  function limitLines(values) {
    return (u) => {
      const ctx = u.ctx;
      ctx.save();
      ctx.strokeStyle = "#c62828";
      ctx.lineWidth = Math.max(1, devicePixelRatio);
      ctx.setLineDash([6 * devicePixelRatio, 4 * devicePixelRatio]);
      for (const v of values) {
        if (v == null) continue;
        const y = u.valToPos(v, "y", true);
        ctx.beginPath();
        ctx.moveTo(u.bbox.left, y);
        ctx.lineTo(u.bbox.left + u.bbox.width, y);
        ctx.stroke();
      }
      ctx.restore();
    };
  }

  function makePlot(el, title, labels, opts = {}) {
    const limits = opts.limits || [];
    const finite = limits.filter((v) => v != null);
    const cfg = {
      title, width: plotWidth(el), height: opts.height || 170,
      scales: {
        x: { time: false },
        y: {
          range: (u, lo, hi) => {
            lo = Math.min(lo ?? 0, ...finite, opts.floor ?? Infinity);
            hi = Math.max(hi ?? 1, ...finite);
            const pad = (hi - lo) * 0.05 || 1;
            return [lo - pad, hi + pad];
          },
        },
      },
      axes: [{ label: opts.small ? null : "t (s)" }, { label: opts.unit || null, size: opts.small ? 58 : 64 }],
      legend: { show: !opts.small },
      cursor: { drag: { x: true, y: false } },
      series: [{ label: "t" }, ...labels.map((label, i) => ({
        label, stroke: COLORS[i % COLORS.length], width: 1.5, spanGaps: false, points: { show: false },
      }))],
      hooks: { draw: [limitLines(limits)] },
    };
    const data = [[], ...labels.map(() => [])];
    return new uPlot(cfg, data, el);
  }

  function buildPlots() {
    for (const p of [plots.speed, plots.override, ...plots.joints.flatMap((j) => [j.q, j.v, j.a])]) if (p) p.destroy();
    plots.joints = [];
    const box = $("#joint-plots");
    box.replaceChildren();
    const p = state.printers.get(state.selected);
    if (!p) { plots.speed = plots.override = null; return; }
    plots.speed = makePlot($("#plot-speed"), "TCF speed", ["set speed", "speed"],
      { unit: "mm/s", floor: 0, height: 220 });
    plots.override = makePlot($("#plot-override"), "Feed override (the limiter's pulses)", ["operator", "limiter"],
      { floor: 0, height: 190 });
    // Three plots a row, one on a narrow screen (the stylesheet's column count).
    const cols = getComputedStyle(box).gridTemplateColumns.split(" ").length;
    const w = Math.floor((box.clientWidth - 8) / cols);
    for (const j of p.joints) {
      const unit = j.unit || "?";      // null: the server cannot build this printer's driver
      const head = document.createElement("div");
      head.className = "jname";
      head.textContent = j.name;
      box.append(head);
      const cell = () => { const d = document.createElement("div"); d.className = "plot"; d.dataset.points = "0"; box.append(d); return d; };
      const small = { small: true, height: 140 };
      const q = makePlot(cell(), `${j.name} position (${unit})`, [j.name], { ...small, limits: [j.lower, j.upper] });
      const v = makePlot(cell(), `${j.name} speed (${unit}/s)`, [j.name], { ...small, limits: [-j.velocity, j.velocity] });
      const a = makePlot(cell(), `${j.name} accel. (${unit}/s²)`, [j.name], { ...small, limits: [-j.acceleration, j.acceleration] });
      for (const u of [q, v, a]) u.setSize({ width: Math.max(120, w), height: 140 });
      plots.joints.push({ q, v, a });
    }
  }

  function redraw() {
    requestAnimationFrame(redraw);
    if (!state.dirty) return;
    state.dirty = false;
    const L = state.live;
    if (!L || !plots.speed) { drawPath(null); return; }
    setData(plots.speed, L.speed);
    setData(plots.override, L.override);
    L.joints.forEach((J, i) => {
      const P = plots.joints[i];
      if (!P) return;
      setData(P.q, J.q); setData(P.v, J.v); setData(P.a, J.a);
    });
    drawPath(L);
    const f = L.figures;
    if (f) {
      const job = state.jobs.get(L.job);
      $("#live-figures").innerHTML = [
        ["progress", `${(100 * f.progress).toFixed(1)} %`], ["s", `${f.s.toFixed(1)} mm`],
        ["speed", `${f.speed.toFixed(1)} mm/s`], ["set speed", `${f.set_speed.toFixed(1)} mm/s`],
        ["operator", fmtOverride(f.override.operator)], ["limiter", fmtOverride(f.override.limiter)],
        ["limiter pulses", String((state.pulses.get(L.job) || {}).n || 0)], ["state", job ? job.state : f.state],
      ].map(([k, v]) => `<div><b>${v}</b><span>${k}</span></div>`).join("");
      renderReadout(f);
    }
  }

  function setData(u, data) {
    u.setData(data);
    u.root.parentElement.dataset.points = String(data[0].length);
  }

  // Views of the job's path: [horizontal, vertical] on the canvas, and the axes they show.
  const ISO_U = Math.SQRT1_2, ISO_V = 1 / Math.sqrt(6);
  const VIEWS = {
    top: { axes: ["x", "y"], at: (p) => [p[0], p[1]] },
    front: { axes: ["x", "z"], at: (p) => [p[0], p[2]] },
    side: { axes: ["y", "z"], at: (p) => [p[1], p[2]] },
    // Seen from (+x, -y, +z): screen right is (1, 1, 0) / sqrt 2, screen up (-1, 1, 2) / sqrt 6.
    iso: { axes: null, at: (p) => [ISO_U * (p[0] + p[1]), ISO_V * (p[1] - p[0] + 2 * p[2])] },
  };
  $("#path-view").addEventListener("change", () => { state.dirty = true; });

  const TRAVELLED = "#0b6bcb";
  const PATH_STYLE = {
    feed: { color: "#b8c2cc", width: 2.5, dash: [] },
    rapid: { color: "#d9480f", width: 1.5, dash: [6, 4] },
  };

  // The machine's position from the last progress frame: the tool point and every joint.
  function renderReadout(f) {
    const p = state.printers.get(state.selected);
    if (f.position) for (const [i, a] of ["x", "y", "z"].entries()) {
      $(`#readout td[data-axis=${a}]`).textContent = f.position[i].toFixed(3);
    }
    const body = $("#readout tbody.joints");
    if (body.children.length !== f.joints.length) {
      body.innerHTML = f.joints.map((_, i) => {
        const j = p && p.joints[i];
        return `<tr><td>${esc(j ? j.name : `joint ${i + 1}`)} (${esc((j && j.unit) || "?")})</td>` +
          `<td class="q" data-joint="${i}"></td><td colspan="2"></td></tr>`;
      }).join("");
    }
    f.joints.forEach((q, i) => { body.querySelector(`td[data-joint="${i}"]`).textContent = q.toFixed(3); });
  }

  // The job's path, the part travelled (up to the tool's s) and the tool.
  function drawPath(L) {
    const canvas = $("#path");
    const ctx = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height;
    ctx.clearRect(0, 0, W, H);
    const path = L && L.path;
    canvas.dataset.points = path ? String(path.points.length) : "0";
    if (!path || !path.points.length) {
      ctx.fillStyle = "#6b7280";
      ctx.font = "13px system-ui";
      ctx.fillText(L ? "loading the path ..." : "no job on this printer yet", 12, 22);
      return;
    }
    const view = VIEWS[$("#path-view").value] || VIEWS.top;
    if (!L.proj || L.proj.view !== view) L.proj = { view, pts: path.points.map(view.at) };
    const pts = L.proj.pts;
    const tool = L.position ? view.at(L.position) : null;
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const [x, y] of tool ? [...pts, tool] : pts) {
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
    const m = 16, k = Math.min((W - 2 * m) / Math.max(x1 - x0, 1e-6), (H - 2 * m) / Math.max(y1 - y0, 1e-6));
    const ox = m + ((W - 2 * m) - k * (x1 - x0)) / 2, oy = m + ((H - 2 * m) - k * (y1 - y0)) / 2;
    const X = (x) => ox + k * (x - x0), Y = (y) => H - (oy + k * (y - y0));
    const s = path.s;
    let done = 0;          // points travelled: the last index with s <= the tool's s
    for (let lo = 0, hi = s.length - 1; lo <= hi;) {
      const mid = (lo + hi) >> 1;
      if (s[mid] <= L.s) { done = mid; lo = mid + 1; } else hi = mid - 1;
    }
    const stroke = (from, to, color, width, toTool = true) => {
      ctx.beginPath();
      ctx.strokeStyle = color;
      ctx.lineWidth = width;
      for (let i = from; i <= to; i++) (i === from ? ctx.moveTo : ctx.lineTo).call(ctx, X(pts[i][0]), Y(pts[i][1]));
      if (toTool && to === done && tool) ctx.lineTo(X(tool[0]), Y(tool[1]));
      ctx.stroke();
    };
    // The path, a stretch of one kind at a time: rapids thin and dashed, feed moves solid.
    const rapid = (i) => {
      const mid = (s[i] + s[i + 1]) / 2;
      return (path.rapids || []).some(([a, b]) => a <= mid && mid <= b);
    };
    const drawn = [];
    for (let i = 0; i < pts.length - 1;) {
      const kind = rapid(i);
      let j = i + 1;
      while (j < pts.length - 1 && rapid(j) === kind) j++;
      const style = kind ? PATH_STYLE.rapid : PATH_STYLE.feed;
      ctx.setLineDash(style.dash.map((d) => d * devicePixelRatio));
      stroke(i, j, style.color, style.width, false);
      // the part travelled, in the travelled colour but still dashed where it is a rapid
      if (L.s > 0 && i <= done) stroke(i, Math.min(j, done), TRAVELLED, style.width + 1, j >= done);
      drawn.push({ kind: kind ? "rapid" : "feed", from: s[i], to: s[j], ...style });
      i = j;
    }
    ctx.setLineDash([]);
    L.drawn = drawn;
    ctx.fillStyle = "#2b8a3e";
    ctx.fillRect(X(pts[0][0]) - 3, Y(pts[0][1]) - 3, 6, 6);
    if (tool) {
      ctx.beginPath();
      ctx.fillStyle = "#c62828";
      ctx.arc(X(tool[0]), Y(tool[1]), 5, 0, 2 * Math.PI);
      ctx.fill();
    }
    ctx.fillStyle = "#6b7280";
    ctx.font = "11px system-ui";
    const [a, b] = view.axes || [];
    ctx.fillText(view.axes ? `${a} ${x0.toFixed(0)}..${x1.toFixed(0)} mm, ${b} ${y0.toFixed(0)}..${y1.toFixed(0)} mm`
      : `isometric, ${path.length_d.toFixed(0)} mm of path`, 8, H - 6);
  }

  // --- events ------------------------------------------------------------------------------

  // The limiter may engage hundreds of times in a job, mostly by a hair: one line per job says how
  // often, and how often it really slowed the feed (below SLOW_DOWN), and how far.
  const SLOW_DOWN = 0.95;
  function addLimiter(f) {
    const o = Number(f.data && f.data.override);
    const p = state.pulses.get(f.job) || { n: 0, slow: 0, low: 1, s: null };
    p.n += 1;
    if (o < SLOW_DOWN) p.slow += 1;
    if (o < p.low) { p.low = o; p.s = f.data.s; }
    state.pulses.set(f.job, p);
    state.dirty = true;
    let li = document.getElementById(`limiter-${f.job}`);
    if (!li) {
      li = document.createElement("li");
      li.id = `limiter-${f.job}`;
      li.className = "limiter";
      li.dataset.at = new Date().toLocaleTimeString();
      $("#events").prepend(li);
    }
    li.dataset.count = String(p.n);
    li.dataset.slow = String(p.slow);
    const worst = p.slow ? `, lowest ${fmtOverride(p.low)} at s = ${Number(p.s).toFixed(1)} mm` : "";
    li.textContent = `${li.dataset.at} ${f.printer} job ${f.job}: limiter engaged ${p.n} ×, ${p.slow} real ` +
      `slow-down${p.slow === 1 ? "" : "s"} (feed below ${fmtOverride(SLOW_DOWN)})${worst}`;
  }

  function addEvent(f) {
    if (f.kind === "limiter" && f.job != null) { addLimiter(f); return; }
    const li = document.createElement("li");
    li.className = f.kind;
    const at = new Date().toLocaleTimeString();
    li.textContent = `${at} ${f.printer}${f.job ? ` job ${f.job}` : ""}: ${f.kind}: ${f.message}`;
    const list = $("#events");
    list.prepend(li);
    while (list.children.length > EVENTS_KEPT) list.lastChild.remove();
  }

  // --- submitting ----------------------------------------------------------------------------

  const GCODE = /\.(ngc|nc|gcode|tap)$/i;

  $("#submit-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const file = $("#job-file").files[0];
    if (!file) return;
    const printer = $("#job-printer").value;
    const params = new URLSearchParams();
    if (printer) params.set("printer", printer);
    if ($("#job-priority").value) params.set("priority", $("#job-priority").value);
    if ($("#job-hold").checked) params.set("hold", "true");
    try {
      let doc = await file.text();
      let note = "";
      if (GCODE.test(file.name)) {
        const gp = new URLSearchParams({ name: file.name.replace(/\.[^.]+$/, "") });
        if (printer) gp.set("printer", printer);
        const conv = await api("POST", `/gcode?${gp}`, doc, "text/plain");
        const warned = conv.diagnostics.filter((d) => d.severity !== "info").length;
        if (warned) note = ` (${warned} G-code warnings)`;
        doc = JSON.stringify(conv.job);
      }
      const job = await api("POST", `/jobs?${params}`, doc);
      toast(`job ${job.id} ${job.name} queued on ${job.printer}${note}`);
      // The answer may come after the job's frames (the dry run's report among them): it must
      // not put the older resource back.
      if (!state.jobs.has(job.id)) state.jobs.set(job.id, job);
      if (job.printer !== state.selected) selectPrinter(job.printer);
      renderPrinter(job.printer);
    } catch (err) {
      toast(`not submitted: ${err.message}`, true);
    }
  });

  // --- helpers -------------------------------------------------------------------------------

  const enc = encodeURIComponent;
  function esc(s) { return String(s).replace(/[&<>"']/g, (c) => `&#${c.charCodeAt(0)};`); }
  function fmtOverride(v) { return `${Math.round(100 * Number(v))} %`; }
  function fmtT(sec) {
    if (!isFinite(sec) || sec < 0) return "";
    if (sec < 60) return `${sec.toFixed(sec < 10 ? 1 : 0)} s`;
    const m = Math.floor(sec / 60);
    return `${m}:${String(Math.round(sec - 60 * m)).padStart(2, "0")} min`;
  }

  window.addEventListener("resize", () => { buildPlots(); state.dirty = true; });
  // The monitor's state for scripts and tests: read-only by convention.
  window.monitor = state;
  connect();
  requestAnimationFrame(redraw);
})();
