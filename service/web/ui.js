// edgeroute operator map. Plain canvas, no library, nothing from another origin.
//
// Draws GET /v1/network?edges=true (lane count as line width), colours it from the frames of
// GET /v1/state/events, plans with POST /v1/routes on two clicks, and lists the models
// (GET /v1/models, operator key) and highlights of /metrics. The operator key lives only in its
// input field: nothing here stores it. window.edgerouteUI exposes what tests and benches read.
"use strict";

(function () {
  const $ = (id) => document.getElementById(id);
  const RAMP = ["#1a9850", "#66bd63", "#a6d96a", "#d9ef8b", "#fee08b", "#fdae61", "#f46d43", "#d73027", "#a50026"];
  const NO_DATA = "#b8bec9";
  const SIGNAL_COLOURS = { 0: "#d73027", 1: "#f5b800", 2: "#1a9850" };
  // Off the traffic ramp, so a candidate never reads as a road's colour.
  const CANDIDATE_COLOURS = ["#7b3294", "#c51b7d", "#0aa5c0", "#6b4423", "#333333", "#e7298a", "#1b9e9e", "#8c6bb1"];
  const ROUTE_COLOUR = "#1f4fd1";
  const STREAM_SILENT_MS = 3500; // no frame for this long: the stream is down, so the state is unknown

  const ui = {
    ready: null,
    network: null,
    crs: "lonlat",
    // *Ms: performance.now() (ms since navigation) when the script started, the network was parsed,
    // and the network was first drawn in full.
    stats: { scriptStartMs: performance.now(), networkParsedMs: null, edges: 0, drawnEdges: 0, firstDrawMs: null, firstDrawDurationMs: null, lastDrawMs: null, maxDrawMs: 0, sumDrawMs: 0, draws: 0, frames: 0, edgeFrames: 0, lastFrameAt: null },
    state: null,
    route: null, // {request, response, drawnEdges}
    highlight: null,
    points: [],
    lastProblem: null,
  };
  window.edgerouteUI = ui;

  // ---- geometry --------------------------------------------------------------------------------
  // World coordinates: metres east/north of the network's centre (lon/lat on an equirectangular
  // projection at the centre's latitude, or the net's own x/y). The view maps them to CSS pixels.
  let world = null; // per edge: Float64Array of x, y pairs
  let worldBox = null;
  let edgeIndex = new Map();
  let lon0 = 0, lat0 = 0, kx = 1, ky = 1;
  const view = { scale: 1, tx: 0, ty: 0 };
  const canvas = $("map");
  const ctx = canvas.getContext("2d");
  let cssW = 0, cssH = 0;

  function toWorld(p) {
    return ui.crs === "lonlat" ? [(p[0] - lon0) * kx, (p[1] - lat0) * ky] : [p[0] - lon0, p[1] - lat0];
  }
  function fromWorld(x, y) {
    return ui.crs === "lonlat" ? [lon0 + x / kx, lat0 + y / ky] : [lon0 + x, lat0 + y];
  }
  function toScreen(x, y) { return [x * view.scale + view.tx, -y * view.scale + view.ty]; }
  function fromScreen(sx, sy) { return [(sx - view.tx) / view.scale, -(sy - view.ty) / view.scale]; }
  // A network point (lon/lat or x/y) in CSS pixels of the canvas: what a test clicks.
  ui.project = (p) => toScreen(...toWorld(p));
  ui.unproject = (sx, sy) => fromWorld(...fromScreen(sx, sy));

  // The listing is columnar (GET /v1/network?edges=true): one flat array of points for every
  // polyline. They go into one Float64Array of world coordinates; each edge gets a view of its part.
  function prepareGeometry(edges) {
    const c = edges.coords, off = edges.offsets, n = edges.ids.length;
    let minX = Infinity, minY = Infinity, maxX = -Infinity, maxY = -Infinity;
    for (let k = 0; k < c.length; k += 2) {
      const x = c[k], y = c[k + 1];
      if (x < minX) minX = x; if (x > maxX) maxX = x;
      if (y < minY) minY = y; if (y > maxY) maxY = y;
    }
    lon0 = (minX + maxX) / 2; lat0 = (minY + maxY) / 2;
    if (ui.crs === "lonlat") { ky = 111320; kx = 111320 * Math.cos(lat0 * Math.PI / 180); }
    const all = new Float64Array(c.length);
    for (let k = 0; k < c.length; k += 2) { all[k] = (c[k] - lon0) * kx; all[k + 1] = (c[k + 1] - lat0) * ky; }
    world = new Array(n);
    edgeIndex = new Map();
    for (let i = 0; i < n; i++) {
      world[i] = all.subarray(2 * off[i], 2 * off[i + 1]);
      edgeIndex.set(edges.ids[i], i);
    }
    worldBox = { x0: (minX - lon0) * kx, y0: (minY - lat0) * ky, x1: (maxX - lon0) * kx, y1: (maxY - lat0) * ky };
  }

  function fitView() {
    if (!worldBox) return;
    const pad = 16;
    const w = Math.max(1, worldBox.x1 - worldBox.x0), h = Math.max(1, worldBox.y1 - worldBox.y0);
    view.scale = Math.min((cssW - 2 * pad) / w, (cssH - 2 * pad) / h);
    view.tx = cssW / 2 - ((worldBox.x0 + worldBox.x1) / 2) * view.scale;
    view.ty = cssH / 2 + ((worldBox.y0 + worldBox.y1) / 2) * view.scale;
  }

  function resize() {
    const rect = canvas.getBoundingClientRect();
    const first = cssW === 0;
    cssW = Math.max(1, rect.width); cssH = Math.max(1, rect.height);
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.round(cssW * dpr); canvas.height = Math.round(cssH * dpr);
    if (first || !ui.userMoved) fitView();
    scheduleDraw();
  }

  // ---- colours ---------------------------------------------------------------------------------
  function badness(i) {
    const s = ui.state;
    if (!s || !s.occupancy_pct) return -1;
    if ($("colour-by").value === "speed") {
      const v = s.speed_pct[i];
      return Math.min(1, Math.max(0, (100 - v) / 90)); // at the limit 0, a tenth of it 1
    }
    return Math.min(1, s.occupancy_pct[i] / 40); // 40 % of the lane length covered: jammed
  }
  function rampIndex(t) { return t < 0 ? -1 : Math.min(RAMP.length - 1, Math.floor(t * RAMP.length)); }

  // Built with the DOM and CSSOM, not markup: the page's CSP refuses inline style attributes.
  function el(tag, text, className) {
    const e = document.createElement(tag);
    if (text) e.textContent = text;
    if (className) e.className = className;
    return e;
  }
  function dot(colour) { const s = el("span"); s.style.background = colour; return s; }

  function drawLegend() {
    const speed = $("colour-by").value === "speed";
    const ramp = el("div", "", "ramp");
    ramp.append(...RAMP.map(dot));
    const ends = el("div", "", "ends");
    ends.append(...(speed ? ["at the limit", "10 % of it"] : ["empty", "≥ 40 % occupied"]).map((t) => el("span", t)));
    const signals = el("div", "signals", "signals");
    signals.append(dot(SIGNAL_COLOURS[2]), "green", dot(SIGNAL_COLOURS[1]), "yellow", dot(SIGNAL_COLOURS[0]), "red");
    $("legend").replaceChildren(el("div", `${speed ? "mean speed / speed limit" : "occupancy"} · width: lanes`), ramp, ends, signals);
  }

  // ---- drawing ---------------------------------------------------------------------------------
  let drawPending = false;
  function scheduleDraw() {
    if (drawPending) return;
    drawPending = true;
    requestAnimationFrame(() => { drawPending = false; draw(); });
  }

  function laneWidth(lanes) { return 0.6 + 0.9 * Math.min(lanes, 5); }

  function strokeEdges(indices, colour, width) {
    ctx.strokeStyle = colour;
    ctx.lineWidth = width;
    ctx.beginPath();
    for (const i of indices) {
      const a = world[i];
      ctx.moveTo(a[0] * view.scale + view.tx, -a[1] * view.scale + view.ty);
      for (let j = 2; j < a.length; j += 2) ctx.lineTo(a[j] * view.scale + view.tx, -a[j + 1] * view.scale + view.ty);
    }
    ctx.stroke();
  }

  function draw() {
    if (!world) return;
    const started = performance.now();
    const dpr = window.devicePixelRatio || 1;
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, cssW, cssH);
    ctx.lineCap = "round"; ctx.lineJoin = "round";
    // One path per (colour, lane count): a few dozen strokes for the whole network.
    const groups = new Map();
    const lanes = ui.network.edges.lanes;
    let drawn = 0;
    for (let i = 0; i < world.length; i++) {
      if (world[i].length < 4) continue;
      const key = (rampIndex(badness(i)) + 1) * 16 + Math.min(lanes[i], 15);
      let g = groups.get(key);
      if (!g) { g = []; groups.set(key, g); }
      g.push(i);
      drawn++;
    }
    for (const [key, indices] of groups) {
      const bin = Math.floor(key / 16) - 1, lanes = key % 16; // bin -1: no live data
      strokeEdges(indices, bin < 0 ? NO_DATA : RAMP[bin], laneWidth(lanes));
    }
    drawSignals();
    drawRoute();
    drawPoints();
    const st = ui.stats, took = performance.now() - started;
    st.drawnEdges = drawn;
    st.lastDrawMs = took; st.sumDrawMs += took; st.maxDrawMs = Math.max(st.maxDrawMs, took);
    st.draws++;
    if (st.firstDrawMs === null) { st.firstDrawMs = performance.now(); st.firstDrawDurationMs = took; }
  }

  function drawSignals() {
    const s = ui.state;
    if (!s || !s.signal || view.scale < 0.05) return;
    const r = Math.max(1.5, Math.min(4, view.scale * 3));
    for (const phase of [0, 1, 2]) {
      ctx.fillStyle = SIGNAL_COLOURS[phase];
      ctx.beginPath();
      for (let i = 0; i < s.signal.length; i++) {
        if (s.signal[i] !== phase) continue;
        const a = world[i], n = a.length;
        if (n < 4) continue;
        // Just before the edge's end, where its vehicles wait.
        const x = a[n - 2] * 0.85 + a[n - 4] * 0.15, y = a[n - 1] * 0.85 + a[n - 3] * 0.15;
        const [sx, sy] = toScreen(x, y);
        ctx.moveTo(sx + r, sy);
        ctx.arc(sx, sy, r, 0, 2 * Math.PI);
      }
      ctx.fill();
    }
  }

  function edgeIndices(ids) {
    const out = [];
    for (const id of ids) { const i = edgeIndex.get(id); if (i !== undefined) out.push(i); }
    return out;
  }

  function drawRoute() {
    const r = ui.route;
    if (!r || !r.response) return;
    const body = r.response;
    body.candidates.forEach((c, n) => {
      if (c.chosen) return;
      const hl = ui.highlight === n;
      ctx.setLineDash(hl ? [] : [6, 4]);
      strokeEdges(edgeIndices(c.edges), CANDIDATE_COLOURS[n % CANDIDATE_COLOURS.length], hl ? 5 : 3);
    });
    ctx.setLineDash([]);
    const chosen = edgeIndices(body.route.edges);
    strokeEdges(chosen, "#ffffff", 9);
    strokeEdges(chosen, ROUTE_COLOUR, 5);
    r.drawnEdges = chosen.map((i) => ui.network.edges.ids[i]);
  }

  function drawPoints() {
    ui.points.forEach((p, n) => {
      const [sx, sy] = ui.project(p);
      ctx.fillStyle = n === 0 ? "#1a9850" : "#d73027";
      ctx.strokeStyle = "#fff"; ctx.lineWidth = 2;
      ctx.beginPath(); ctx.arc(sx, sy, 7, 0, 2 * Math.PI); ctx.fill(); ctx.stroke();
      ctx.fillStyle = "#fff"; ctx.font = "bold 9px system-ui"; ctx.textAlign = "center"; ctx.textBaseline = "middle";
      ctx.fillText(n === 0 ? "A" : "B", sx, sy);
    });
  }

  // ---- HTTP and problems -----------------------------------------------------------------------
  function authHeaders() {
    const key = $("api-key").value.trim();
    return key ? { Authorization: `Bearer ${key}` } : {};
  }

  // The RFC 9457 problem of a failed response as one readable text: status, title, detail, and
  // each field's error of a 422.
  async function problemText(response) {
    const type = response.headers.get("content-type") || "";
    let text = `${response.status} ${response.statusText}`;
    if (type.includes("json")) {
      try {
        const p = await response.json();
        ui.lastProblem = p;
        text = `${p.status || response.status} ${p.title || response.statusText}: ${p.detail || "(no detail)"}`;
        if (Array.isArray(p.errors)) for (const e of p.errors) text += `\n• ${(e.loc || []).join(".")}: ${e.msg || e.message || JSON.stringify(e)}`;
      } catch (err) { text += " (unreadable problem body)"; }
    } else {
      const body = (await response.text()).slice(0, 300);
      if (body) text += `: ${body}`;
    }
    return text;
  }

  function showProblem(id, text) {
    const el = $(id);
    if (text) { el.textContent = text; el.hidden = false; } else { el.textContent = ""; el.hidden = true; }
  }

  async function call(path, options, problemId) {
    let response;
    try {
      response = await fetch(path, options);
    } catch (err) {
      showProblem(problemId, `the node did not answer: ${err.message}`);
      return null;
    }
    if (!response.ok) {
      showProblem(problemId, await problemText(response));
      return null;
    }
    showProblem(problemId, null);
    return response;
  }

  // ---- live state ------------------------------------------------------------------------------
  let lastFrameWall = 0;
  let frameAge = null;

  function setBadge(stale, reason) {
    const badge = $("state-badge");
    badge.textContent = stale ? "stale" : "live";
    badge.className = `badge ${stale ? "stale" : "live"}`;
    badge.dataset.stale = String(stale);
    $("state-reason").textContent = stale && reason ? reason : "";
    $("state-reason").title = stale && reason ? reason : "";
  }

  function applyFrame(frame) {
    const s = ui.state || {};
    // Per-edge arrays come only when the snapshot changed; the rest of each frame always.
    if (frame.occupancy_pct) { s.occupancy_pct = frame.occupancy_pct; s.speed_pct = frame.speed_pct; s.signal = frame.signal; ui.stats.edgeFrames++; }
    for (const k of ["seq", "sim_time", "age_s", "stale", "live", "reason", "stale_after_s"]) s[k] = frame[k];
    ui.state = s;
    ui.stats.frames++;
    ui.stats.lastFrameAt = performance.now();
    lastFrameWall = Date.now();
    frameAge = frame.age_s;
    setBadge(frame.stale, frame.reason);
    $("state-seq").textContent = frame.live ? `seq ${frame.seq} · sim ${formatClock(frame.sim_time)}` : "no live state yet";
    tickAge();
    if (frame.occupancy_pct) scheduleDraw();
  }

  function formatClock(t) {
    const s = Math.floor(t % 86400), h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60);
    return `${String(h).padStart(2, "0")}:${String(m).padStart(2, "0")}`;
  }

  function tickAge() {
    if (frameAge === null) return;
    const since = (Date.now() - lastFrameWall) / 1000;
    const live = ui.state && ui.state.live;
    $("state-age").textContent = live ? `age ${(frameAge + since).toFixed(1)} s` : "age –";
    if (Date.now() - lastFrameWall > STREAM_SILENT_MS) setBadge(true, "no frame from the state stream (reconnecting)");
  }

  function openStream() {
    const source = new EventSource("v1/state/events");
    source.addEventListener("state", (event) => applyFrame(JSON.parse(event.data)));
    source.onerror = () => { if (Date.now() - lastFrameWall > STREAM_SILENT_MS) setBadge(true, "the state stream is down (reconnecting)"); };
    ui.stream = source;
  }

  // ---- routes ----------------------------------------------------------------------------------
  function pointBody(p) {
    return ui.crs === "lonlat" ? { lon: +p[0].toFixed(7), lat: +p[1].toFixed(7) } : { x: +p[0].toFixed(2), y: +p[1].toFixed(2) };
  }

  function routeRequest() {
    const body = { source: pointBody(ui.points[0]), destination: pointBody(ui.points[1]) };
    const driver = $("driver-id").value.trim();
    const k = $("k").value.trim();
    if (k) body.k = Number(k);
    if ($("pref-use").checked) {
      body.preferences = {};
      for (const a of ["road_type", "lanes", "complexity", "traffic"]) body.preferences[a] = $(`pref-${a}`).value;
      body.preferences.priorities = $("pref-priorities").value.split(",").map((s) => s.trim()).filter(Boolean);
    }
    if (driver) body.driver_id = driver;
    return body;
  }

  async function plan() {
    if (ui.points.length < 2) return;
    const request = routeRequest();
    ui.route = { request, response: null, drawnEdges: [], pending: true };
    $("route-summary").textContent = "planning…";
    const response = await call("v1/routes", { method: "POST", headers: { "Content-Type": "application/json", ...authHeaders() }, body: JSON.stringify(request) }, "route-problem");
    if (!response) {
      ui.route = { request, response: null, drawnEdges: [], failed: true };
      $("route-summary").textContent = "";
      $("candidates").hidden = true; $("route-edges-box").hidden = true;
      scheduleDraw();
      return;
    }
    ui.route = { request, response: await response.json(), drawnEdges: [] };
    ui.highlight = null;
    showRoute(ui.route.response);
    draw();
    loadMetrics(); // this route is in the counts now
  }

  function fmt(v, digits = 1) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }

  function showRoute(body) {
    const m = body.model, r = body.route, snap = body.snapshot;
    const rows = [
      ["model", `${m.id}@${m.version} (${m.kind})`],
      ["similarity", m.similarity === null ? "– (generic)" : fmt(m.similarity, 3)],
      ["ETA", `${fmt(r.eta_s)} s`],
      ["free-flow", `${fmt(r.route_ideal_time_s)} s (best ${fmt(r.request_ideal_time_s)} s)`],
      ["length", `${fmt(r.length_m, 0)} m, ${r.edges.length} edges`],
      ["from → to", `${body.source.junction} → ${body.destination.junction}`],
      ["planned on", `seq ${snap.seq}, age ${fmt(snap.age_s)} s${snap.stale ? " (stale)" : ""}`],
    ];
    const dl = document.createElement("dl");
    for (const [k, v] of rows) { const dt = document.createElement("dt"); dt.textContent = k; const dd = document.createElement("dd"); dd.textContent = v; dl.append(dt, dd); }
    const summary = $("route-summary");
    summary.replaceChildren(dl);
    for (const d of body.degraded || []) { const p = document.createElement("div"); p.className = "degraded"; p.textContent = `degraded: ${d}`; summary.append(p); }
    const tbody = $("candidates").querySelector("tbody");
    tbody.replaceChildren();
    body.candidates.forEach((c, n) => {
      const tr = document.createElement("tr");
      if (c.chosen) tr.className = "chosen";
      const colour = c.chosen ? ROUTE_COLOUR : CANDIDATE_COLOURS[n % CANDIDATE_COLOURS.length];
      const cells = [`${n + 1}${c.chosen ? " ✓" : ""}`, fmt(c.q_value, 3), fmt(c.eta_s), fmt(c.route_ideal_time_s), fmt(c.length_m, 0), String(c.edges.length)];
      cells.forEach((text, j) => {
        const td = document.createElement("td");
        if (j === 0) { const sw = document.createElement("span"); sw.className = "swatch"; sw.style.background = colour; td.append(sw); }
        td.append(text);
        tr.append(td);
      });
      tr.addEventListener("mouseenter", () => { ui.highlight = n; scheduleDraw(); });
      tr.addEventListener("mouseleave", () => { ui.highlight = null; scheduleDraw(); });
      tbody.append(tr);
    });
    $("candidates").hidden = false;
    const list = $("route-edges");
    list.replaceChildren(...r.edges.map((id) => { const li = document.createElement("li"); li.textContent = id; return li; }));
    $("route-edges-box").hidden = false;
  }

  function showPoints() {
    const f = (p) => (p ? (ui.crs === "lonlat" ? `${p[0].toFixed(5)}, ${p[1].toFixed(5)}` : `${p[0].toFixed(0)}, ${p[1].toFixed(0)} m`) : "–");
    $("points").textContent = `origin ${f(ui.points[0])} · destination ${f(ui.points[1])}`;
    $("replan").disabled = ui.points.length < 2;
  }

  // ---- pointer: click to pick, drag to pan, wheel to zoom ---------------------------------------
  let down = null;
  canvas.addEventListener("pointerdown", (e) => { down = { x: e.offsetX, y: e.offsetY, tx: view.tx, ty: view.ty, moved: false }; canvas.setPointerCapture(e.pointerId); });
  canvas.addEventListener("pointermove", (e) => {
    if (!down) return;
    const dx = e.offsetX - down.x, dy = e.offsetY - down.y;
    if (!down.moved && Math.hypot(dx, dy) < 4) return;
    down.moved = true; ui.userMoved = true;
    view.tx = down.tx + dx; view.ty = down.ty + dy;
    scheduleDraw();
  });
  canvas.addEventListener("pointerup", (e) => {
    const was = down; down = null;
    if (!was || was.moved || !world) return;
    const p = ui.unproject(e.offsetX, e.offsetY);
    if (ui.points.length >= 2) { ui.points = []; ui.route = null; }
    ui.points.push(p);
    showPoints();
    scheduleDraw();
    if (ui.points.length === 2) plan();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const f = Math.exp(-e.deltaY * 0.0015);
    view.tx = e.offsetX - (e.offsetX - view.tx) * f;
    view.ty = e.offsetY - (e.offsetY - view.ty) * f;
    view.scale *= f; ui.userMoved = true;
    scheduleDraw();
  }, { passive: false });

  $("clear").addEventListener("click", () => { ui.points = []; ui.route = null; showPoints(); showProblem("route-problem", null); $("route-summary").textContent = ""; $("candidates").hidden = true; $("route-edges-box").hidden = true; scheduleDraw(); });
  $("replan").addEventListener("click", plan);
  $("colour-by").addEventListener("change", () => { drawLegend(); scheduleDraw(); });

  // ---- models and metrics ----------------------------------------------------------------------
  async function loadModels() {
    const response = await call("v1/models", { headers: authHeaders() }, "models-problem");
    const table = $("models");
    if (!response) { table.hidden = true; return; }
    const models = await response.json();
    const tbody = table.querySelector("tbody");
    tbody.replaceChildren();
    models.sort((a, b) => Number(b.active) - Number(a.active) || a.id.localeCompare(b.id) || b.version - a.version);
    for (const m of models) {
      const tr = document.createElement("tr");
      for (const text of [m.ref, m.kind, m.active ? "✓" : "", m.serving ? "✓" : ""]) { const td = document.createElement("td"); td.textContent = text; tr.append(td); }
      tbody.append(tr);
    }
    if (!models.length) { const tr = document.createElement("tr"); const td = document.createElement("td"); td.colSpan = 4; td.textContent = "no model uploaded"; tr.append(td); tbody.append(tr); }
    table.hidden = false;
  }
  $("load-models").addEventListener("click", loadModels);
  $("api-key").addEventListener("change", loadModels);

  function parseMetrics(text) {
    const series = [];
    for (const line of text.split("\n")) {
      if (!line || line[0] === "#") continue;
      const m = line.match(/^([a-zA-Z_:][\w:]*)(\{([^}]*)\})?\s+(\S+)/);
      if (!m) continue;
      const labels = {};
      if (m[3]) for (const pair of m[3].matchAll(/(\w+)="((?:[^"\\]|\\.)*)"/g)) labels[pair[1]] = pair[2];
      series.push({ name: m[1], labels, value: Number(m[4]) });
    }
    return series;
  }

  function quantile(buckets, count, q) {
    const target = q * count;
    for (const [le, c] of buckets) if (c >= target) return le;
    return Infinity;
  }

  async function loadMetrics() {
    const response = await call("metrics", {}, "metrics-problem");
    if (!response) return;
    const series = parseMetrics(await response.text());
    const sum = (name, pred = () => true) => series.filter((s) => s.name === name && pred(s)).reduce((a, s) => a + s.value, 0);
    const count = sum("edgeroute_route_latency_seconds_count");
    const total = sum("edgeroute_route_latency_seconds_sum");
    // Each worker has its own series: sum them per bucket bound.
    const perBound = new Map();
    for (const b of series.filter((x) => x.name === "edgeroute_route_latency_seconds_bucket")) {
      const le = b.labels.le === "+Inf" ? Infinity : Number(b.labels.le);
      perBound.set(le, (perBound.get(le) || 0) + b.value);
    }
    const buckets = [...perBound].sort((a, b) => a[0] - b[0]);
    const by = (name, label) => series.filter((s) => s.name === name).map((s) => `${s.labels[label]} ${s.value}`).join(", ") || "none";
    const statuses = {};
    for (const s of series.filter((x) => x.name === "edgeroute_http_requests_total")) { const c = `${s.labels.status[0]}xx`; statuses[c] = (statuses[c] || 0) + s.value; }
    const rows = [
      ["routes served", String(count)],
      ["route latency", count ? `mean ${(1000 * total / count).toFixed(1)} ms · p50 ≤ ${(1000 * quantile(buckets, count, 0.5)).toFixed(1)} ms · p99 ≤ ${(1000 * quantile(buckets, count, 0.99)).toFixed(1)} ms` : "–"],
      ["model selections", by("edgeroute_model_selections_total", "model")],
      ["re-plans", by("edgeroute_replans_total", "reason")],
      ["HTTP responses", Object.entries(statuses).sort().map(([k, v]) => `${k} ${v}`).join(", ") || "none"],
      ["state age", (() => { const a = sum("edgeroute_state_age_seconds"); return Number.isFinite(a) ? `${a.toFixed(1)} s` : "no state"; })()],
      ["state stale", sum("edgeroute_state_stale") ? "yes" : "no"],
    ];
    const dl = $("metrics");
    dl.replaceChildren();
    for (const [k, v] of rows) { const dt = document.createElement("dt"); dt.textContent = k; const dd = document.createElement("dd"); dd.textContent = v; dl.append(dt, dd); }
  }

  // ---- start -----------------------------------------------------------------------------------
  async function start() {
    drawLegend();
    const response = await call("v1/network?edges=true", {}, "network-error");
    if (!response) return;
    ui.network = await response.json();
    ui.stats.networkParsedMs = performance.now();
    ui.crs = ui.network.edges.crs;
    ui.stats.edges = ui.network.edges.ids.length;
    prepareGeometry(ui.network.edges);
    new ResizeObserver(resize).observe(canvas);
    resize();
    draw();
    openStream();
    setInterval(tickAge, 250);
    loadModels();
    loadMetrics();
    setInterval(loadMetrics, 5000);
  }
  ui.ready = start();
})();
