// DREUS rescue console. Plain DOM and a canvas, no framework, nothing from another origin.
// Rules: every text a person or the swarm wrote goes into the page with textContent (never innerHTML),
// the token lives in sessionStorage (this tab only) and travels only in the Authorization header, and
// updates are pushed by the server (/events, read with fetch since EventSource cannot send a header).
"use strict";

(function () {
  const KEY = "dreus.console.token";
  const $ = (id) => document.getElementById(id);
  const S = {
    token: null, me: null, survivors: [], alerts: [], uavs: [], damage: [], coverage: null,
    trails: new Map(), selected: null, stream: null, now: 0, pending: new Set(), timer: null,
    lastMetrics: null, healthAt: 0, byId: new Map(), since: null, fullAt: 0, hinted: false, debris: [],
    faceUrl: null,
  };
  const FULL_EVERY_MS = 30000; // all survivors re-read this often (priorities are re-scored without a sighting)
  const TRAIL = 40; // positions kept per UAV

  // ---------- small helpers ----------
  function el(tag, text, cls) {
    const e = document.createElement(tag);
    if (text !== undefined && text !== null) e.textContent = String(text);
    if (cls) e.className = cls;
    return e;
  }
  function clear(node) { while (node.firstChild) node.removeChild(node.firstChild); }
  function status(text) { $("status").textContent = text || ""; }
  function fmt(v, d) { return typeof v === "number" ? v.toFixed(d) : "?"; }
  function detailOf(body) {
    if (!body) return "";
    if (typeof body.detail === "string") return body.detail;
    if (Array.isArray(body.detail)) return body.detail.map((d) => d.msg).join("; ");
    return "";
  }

  class ApiError extends Error {
    constructor(status, detail) { super(`${status}: ${detail}`); this.status = status; this.detail = detail; }
  }

  async function api(path, opts) {
    const o = opts || {};
    const headers = Object.assign({ Authorization: "Bearer " + S.token }, o.headers || {});
    const r = await fetch(path, Object.assign({}, o, { headers, cache: "no-store" }));
    let body = null;
    const type = r.headers.get("content-type") || "";
    if (type.includes("json")) body = await r.json();
    else body = await r.text();
    if (!r.ok) {
      const err = new ApiError(r.status, detailOf(body) || r.statusText);
      if (r.status === 401 && S.token) logout("Your token was refused: " + err.detail);
      throw err;
    }
    return body;
  }

  // an image (a face) as a blob: URL, since an <img src> cannot send the Authorization header
  async function apiBlob(path) {
    const r = await fetch(path, { headers: { Authorization: "Bearer " + S.token }, cache: "no-store" });
    if (!r.ok) {
      const type = r.headers.get("content-type") || "";
      const err = new ApiError(r.status, detailOf(type.includes("json") ? await r.json() : null) || r.statusText);
      if (r.status === 401 && S.token) logout("Your token was refused: " + err.detail);
      throw err;
    }
    return { blob: await r.blob(), headers: r.headers };
  }

  // ---------- login ----------
  async function login(token) {
    S.token = token;
    try {
      S.me = await api("me");
    } catch (e) {
      S.token = null;
      sessionStorage.removeItem(KEY);
      $("login-error").textContent = e instanceof ApiError ? e.detail : "the database cannot be reached: " + e;
      return false;
    }
    sessionStorage.setItem(KEY, token);
    $("token").value = "";
    $("login-error").textContent = "";
    $("who").textContent = `${S.me.name} (${S.me.role})`;
    $("login-view").hidden = true;
    $("app-view").hidden = false;
    $("logout").hidden = false;
    const canAct = S.me.role !== "reader";
    $("alert-role").textContent = canAct ? "" : "Your role is reader: acknowledging and resolving need a responder.";
    document.body.dataset.role = S.me.role;
    startStream();
    await refreshAll();
    return true;
  }

  function logout(reason) {
    S.token = null;
    S.me = null;
    sessionStorage.removeItem(KEY);
    if (S.stream) { S.stream.abort(); S.stream = null; }
    S.trails.clear();
    S.selected = null;
    showFace("hidden", "");
    $("detail").hidden = true;
    S.byId = new Map();
    S.since = null;
    $("app-view").hidden = true;
    $("login-view").hidden = false;
    $("logout").hidden = true;
    $("who").textContent = "";
    setLive(false);
    $("login-error").textContent = reason || "";
    delete document.body.dataset.role;
  }

  // ---------- pushed updates ----------
  function setLive(on) {
    const b = $("live");
    b.textContent = on ? "live" : "offline";
    b.className = "badge " + (on ? "on" : "off");
  }

  function startStream() {
    if (S.stream) S.stream.abort();
    const ctrl = new AbortController();
    S.stream = ctrl;
    readStream(ctrl).catch(() => {}).finally(() => {
      setLive(false);
      if (S.stream === ctrl && S.token) { // dropped: reconnect, then refetch what may have been missed
        setTimeout(() => { if (S.stream === ctrl && S.token) { startStream(); schedule("all"); } }, 2000);
      }
    });
  }

  async function readStream(ctrl) {
    const r = await fetch("events", { headers: { Authorization: "Bearer " + S.token, Accept: "text/event-stream" },
                                      signal: ctrl.signal, cache: "no-store" });
    if (!r.ok || !r.body) throw new Error("events: " + r.status);
    const reader = r.body.getReader();
    const decoder = new TextDecoder();
    let buf = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      buf += decoder.decode(value, { stream: true });
      let cut;
      while ((cut = buf.indexOf("\n\n")) >= 0) {
        const frame = buf.slice(0, cut);
        buf = buf.slice(cut + 2);
        let kind = "message";
        let data = "";
        for (const line of frame.split("\n")) {
          if (line.startsWith("event: ")) kind = line.slice(7);
          else if (line.startsWith("data: ")) data += line.slice(6);
          else if (line.startsWith(":")) kind = "keepalive";
        }
        onEvent(kind, data ? JSON.parse(data) : {});
      }
    }
  }

  function onEvent(kind, data) {
    switch (kind) {
      case "hello": setLive(true); break;
      case "uavs": mergeUavs(data.uavs || []); draw(); break;
      case "debris": S.debris = Array.isArray(data.debris) ? data.debris : []; draw(); break;
      case "survivors": // the changed survivors come with the event; "full": re-read them all
        if (typeof data.full === "boolean") S.hinted = true;
        if (data.full || !S.hinted) schedule("survivors");
        else if (data.changed && S.since !== null) mergeSurvivors(data.changed);
        break;
      case "alerts": case "alert": schedule("alerts"); break;
      case "coverage": schedule("coverage"); break;
      case "damage": schedule("damage"); break;
      case "resync": schedule("all"); break;
      default: break;
    }
    if (Date.now() - S.healthAt > 2000) schedule("health");
  }

  // refetches are coalesced: many events within 400 ms cost one request per list
  function schedule(what) {
    if (what === "all") ["survivors", "alerts", "coverage", "damage", "uavs", "health"].forEach((w) => S.pending.add(w));
    else S.pending.add(what);
    if (!S.timer) S.timer = setTimeout(flush, 400);
  }

  async function flush() {
    S.timer = null;
    const todo = Array.from(S.pending);
    S.pending.clear();
    await Promise.all(todo.map((w) => LOADERS[w]().catch((e) => status(`${w}: ${e.message}`))));
    draw();
  }

  // ---------- loading ----------
  // the survivors a batch changed are pushed in the "survivors" event (columns, from the writer's memory:
  // no query per console); every survivor (the GeoJSON export) is read at first, on "full" (every 30 s,
  // all consoles at once: the server answers them with one query) and after a resync. A server that
  // pushes no changes: every 30 s, and in between those seen since the newest one held.
  function mergeSurvivors(ch) {
    const fields = Object.keys(ch).filter((k) => k !== "id");
    (ch.id || []).forEach((id, i) => {
      const s = S.byId.get(id) || { id, status: "located", first_seen_s: ch.last_seen_s[i], reacquaintances: 0 };
      for (const f of fields) s[f] = ch[f][i];
      S.byId.set(id, s);
    });
    sortSurvivors();
  }

  function sortSurvivors() {
    S.survivors = Array.from(S.byId.values()).sort((a, b) => b.priority - a.priority || a.id - b.id);
    S.now = S.survivors.reduce((m, s) => Math.max(m, s.last_seen_s), S.now);
    S.since = S.survivors.length ? S.now : 0;
    renderSurvivors();
    draw();
  }

  async function loadSurvivors() {
    const since = S.since;
    const full = S.since === null || S.hinted || Date.now() - S.fullAt > FULL_EVERY_MS;
    if (full) {
      const fc = await api("survivors?format=geojson");
      S.byId = new Map(fc.features.map((f) => [f.properties.id, f.properties]));
      S.fullAt = Date.now();
    } else {
      const page = await api(`survivors?since=${since}&sort=-last_seen&limit=500`);
      if (page.total > page.items.length) { S.since = null; return loadSurvivors(); } // too many: read all
      for (const s of page.items) S.byId.set(s.id, s);
    }
    sortSurvivors();
    if (S.selected !== null) loadDetail(S.selected).catch(() => {});
  }

  async function loadAlerts() {
    const page = await api("alerts?state=open&state=acknowledged&limit=200&sort=-priority");
    S.alerts = page.items;
    $("alert-count").textContent = `(${page.total})`;
    renderAlerts();
    // a survivor's status follows its alert (pushed changes carry no status; the full read every 30 s does)
    let moved = false;
    for (const a of S.alerts) {
      const s = S.byId.get(a.survivor_id);
      const status = a.state === "open" ? "alerted" : "responding";
      if (s && s.status !== status && s.status !== "resolved") { s.status = status; moved = true; }
    }
    if (moved) renderSurvivors();
  }

  async function loadCoverage() { S.coverage = await api("coverage"); }

  async function pages(path) {
    const out = [];
    for (let offset = 0; ; offset += 500) {
      const page = await api(`${path}${path.includes("?") ? "&" : "?"}limit=500&offset=${offset}`);
      out.push(...page.items);
      if (out.length >= page.total || page.items.length === 0) return out;
    }
  }

  async function loadDamage() { S.damage = await pages("damage"); }
  async function loadUavs() { mergeUavs(await pages("uavs")); }

  function mergeUavs(list) {
    for (const u of list) {
      const prev = S.uavs.find((x) => x.uav_id === u.uav_id);
      if (prev) Object.assign(prev, u); else S.uavs.push(Object.assign({}, u));
      const t = S.trails.get(u.uav_id) || [];
      const last = t[t.length - 1];
      if (!last || last[0] !== u.x || last[1] !== u.y) t.push([u.x, u.y]);
      while (t.length > TRAIL) t.shift();
      S.trails.set(u.uav_id, t);
    }
    S.uavs.sort((a, b) => a.uav_id - b.uav_id);
  }

  function metric(text, name) {
    const m = text.match(new RegExp("^" + name + " ([0-9.eE+-]+)$", "m"));
    return m ? Number(m[1]) : null;
  }

  async function loadHealth() {
    S.healthAt = Date.now();
    const ready = await fetch("readyz", { cache: "no-store" }).then((r) => r.json()).catch(() => null);
    $("h-ready").textContent = ready === null ? "unreachable" : ready.ready ? "ready" : "not ready: " + ready.reason;
    const text = await fetch("metrics", { cache: "no-store" }).then((r) => r.text()).catch(() => "");
    const acked = metric(text, "dreus_db_bus_acked");
    const queue = metric(text, "dreus_db_queue_depth");
    const refused = metric(text, "dreus_db_refused_queue_full");
    $("h-queue").textContent = queue === null ? "no ingestion (REST only)" : String(queue);
    $("h-drops").textContent = refused === null ? "-" : String(refused);
    const t = Date.now() / 1000;
    if (acked !== null && S.lastMetrics && t > S.lastMetrics[0]) {
      $("h-rate").textContent = `${((acked - S.lastMetrics[1]) / (t - S.lastMetrics[0])).toFixed(0)} writes/s`;
    } else if (acked === null) {
      $("h-rate").textContent = "-";
    }
    if (acked !== null) S.lastMetrics = [t, acked];
    // the perception manager's last report, as the database heard it on the bus (none: simulated sightings)
    const depth = metric(text, "dreus_db_perception_queue_depth");
    const age = metric(text, "dreus_db_perception_age_s");
    const stages = [...text.matchAll(/^dreus_db_perception_([a-z_]+)_depth ([0-9.]+)$/gm)]
      .filter((m) => m[1] !== "queue").map((m) => `${m[1]} ${Number(m[2])}`);
    $("h-perception").textContent = depth === null ? "no reports (simulated or no perception)"
      : `${depth}${stages.length ? " (" + stages.join(", ") + ")" : ""}${age > 5 ? `, ${age.toFixed(0)} s ago` : ""}`;
    const dropped = metric(text, "dreus_db_perception_dropped");
    $("h-perception-drops").textContent = dropped === null ? "-" : String(dropped);
  }

  const LOADERS = { survivors: loadSurvivors, alerts: loadAlerts, coverage: loadCoverage, damage: loadDamage,
                    uavs: loadUavs, health: loadHealth };

  async function refreshAll() {
    try {
      await Promise.all([loadCoverage(), loadDamage(), loadUavs(), loadSurvivors(), loadAlerts()]);
      await loadHealth();
      status("");
    } catch (e) {
      status("loading failed: " + e.message);
    }
    draw();
  }

  // ---------- lists ----------
  function renderSurvivors() {
    const body = $("survivors").tBodies[0];
    clear(body);
    $("survivor-count").textContent = `(${S.survivors.length})`;
    for (const s of S.survivors.slice(0, 100)) { // the export is most urgent first already
      const tr = el("tr");
      tr.dataset.id = s.id;
      if (s.id === S.selected) tr.className = "selected";
      tr.append(el("td", s.id), el("td", fmt(s.priority, 2)), el("td", s.emotion), el("td", s.status),
                el("td", `${fmt(S.now - s.last_seen_s, 0)} s ago`));
      tr.addEventListener("click", () => select(s.id));
      body.append(tr);
    }
  }

  function renderAlerts() {
    const list = $("alerts");
    clear(list);
    const canAct = S.me && S.me.role !== "reader";
    for (const a of S.alerts) {
      const li = el("li");
      li.dataset.alert = a.id;
      li.dataset.state = a.state;
      const head = el("div", null, "alert-head");
      head.append(el("strong", `#${a.id}`), el("span", a.state, "alert-state " + a.state),
                  el("span", `survivor ${a.survivor_id}`), el("span", `priority ${fmt(a.priority, 2)}`, "muted"));
      head.addEventListener("click", () => select(a.survivor_id));
      li.append(head);
      if (a.acknowledged_by) li.append(el("div", `acknowledged by ${a.acknowledged_by}`, "muted"));
      const note = el("div", a.note || "", "alert-note"); // user text: textContent only
      note.dataset.role = "note";
      li.append(note);
      const actions = el("div", null, "alert-actions");
      const input = el("input");
      input.placeholder = "note (optional)";
      input.maxLength = 500;
      input.disabled = !canAct;
      const ack = el("button", "Acknowledge");
      ack.type = "button";
      ack.dataset.action = "ack";
      ack.disabled = !canAct || a.state !== "open";
      const resolve = el("button", "Resolve");
      resolve.type = "button";
      resolve.dataset.action = "resolve";
      resolve.disabled = !canAct;
      if (!canAct) { ack.title = resolve.title = "needs the responder role"; }
      ack.addEventListener("click", () => act(a.id, "ack", input.value));
      resolve.addEventListener("click", () => act(a.id, "resolve", input.value));
      actions.append(input, ack, resolve);
      li.append(actions);
      list.append(li);
    }
  }

  async function act(id, what, note) {
    try {
      const body = note ? JSON.stringify({ note }) : undefined;
      await api(`alerts/${id}/${what}`, { method: "POST", body,
                                         headers: body ? { "Content-Type": "application/json" } : {} });
      status(`alert ${id}: ${what === "ack" ? "acknowledged" : "resolved"}`);
    } catch (e) {
      status(`alert ${id}: ${e.detail || e.message}`);
    }
    await loadAlerts().catch(() => {});
  }

  // ---------- a survivor's panel ----------
  function select(id) {
    S.selected = id;
    renderSurvivors();
    loadDetail(id).catch((e) => status(`survivor ${id}: ${e.detail || e.message}`));
    draw();
  }

  // the survivor's face (responders and admins; faces are personal data): fetched with the token, shown from
  // a blob: URL (the only image source the policy adds to 'self'), the previous one revoked
  function showFace(state, note, url) {
    const img = $("d-face");
    if (S.faceUrl && S.faceUrl !== url) { URL.revokeObjectURL(S.faceUrl); S.faceUrl = null; }
    $("d-face-box").dataset.face = state;
    $("d-face-note").textContent = note;
    if (url) { S.faceUrl = url; img.src = url; img.hidden = false; }
    else { img.removeAttribute("src"); img.hidden = true; }
  }

  async function loadFace(id) {
    if (!S.me || S.me.role === "reader") { showFace("hidden", "faces hidden for your role"); return; }
    showFace("loading", "");
    let got;
    try {
      got = await apiBlob(`survivors/${id}/face`);
    } catch (e) {
      if (S.selected !== id) return;
      if (e.status === 404) showFace("none", "no face seen");
      else if (e.status === 403) showFace("hidden", "faces hidden for your role");
      else showFace("error", `face: ${e.detail || e.message}`);
      return;
    }
    if (S.selected !== id) return;
    const t = Number(got.headers.get("x-face-time-s")), uav = got.headers.get("x-face-uav");
    showFace("shown", Number.isFinite(t) ? `seen at t=${t.toFixed(0)} s by UAV ${uav}` : "", URL.createObjectURL(got.blob));
  }

  async function loadDetail(id) {
    const [s, sightings] = await Promise.all([api(`survivors/${id}`), api(`survivors/${id}/sightings?limit=500`)]);
    if (S.selected !== id) return;
    $("detail").hidden = false;
    loadFace(id).catch((e) => showFace("error", `face: ${e.message}`));
    $("d-id").textContent = `#${s.id}`;
    const dl = $("d-fields");
    clear(dl);
    const rows = [["priority", fmt(s.priority, 2)], ["status", s.status], ["emotion", s.emotion],
                  ["position (cells)", `${fmt(s.x, 1)}, ${fmt(s.y, 1)}`], ["moved at most", `${fmt(s.max_disp, 1)} cells`],
                  ["first / last seen", `${fmt(s.first_seen_s, 0)} s / ${fmt(s.last_seen_s, 0)} s`],
                  ["sightings", s.sightings], ["face encoding", s.has_encoding ? "stored" : "none"]];
    if (s.emotion_scores) rows.push(["emotion scores", s.emotion_scores.map((v) => v.toFixed(2)).join(" ")]);
    if (s.priority_terms) { // what the priority is made of, now
      const t = s.priority_terms;
      rows.splice(1, 0, ["priority terms", `distress ${fmt(t.distress, 2)} + unseen ${fmt(t.unseen, 2)} + ` +
                                           `immobile ${fmt(t.immobile, 2)} + near severe damage ${fmt(t.near_severe, 2)}`]);
    }
    for (const [k, v] of rows) dl.append(el("dt", k), el("dd", v));
    const list = $("d-sightings");
    clear(list);
    for (const g of sightings.items.slice(-20).reverse()) {
      list.append(el("li", `t=${fmt(g.time_s, 1)} s  UAV ${g.uav_id}  track ${g.track_id}  ` +
                           `(${fmt(g.x, 1)}, ${fmt(g.y, 1)})  by ${g.matched_by}  conf ${fmt(g.confidence, 2)}`));
    }
    drawTimeline(sightings.items);
  }

  function drawTimeline(items) {
    const c = $("d-timeline");
    const ctx = c.getContext("2d");
    ctx.clearRect(0, 0, c.width, c.height);
    if (!items.length) return;
    const t0 = items[0].time_s;
    const t1 = Math.max(items[items.length - 1].time_s, t0 + 1);
    ctx.fillStyle = "#4fa3ff";
    for (const g of items) {
      const x = 4 + (c.width - 8) * (g.time_s - t0) / (t1 - t0);
      const h = (c.height - 10) * Math.max(0, Math.min(1, g.confidence));
      ctx.fillRect(x - 1, c.height - 4 - h, 2, h);
    }
  }

  // ---------- the map ----------
  let frame = 0;
  function draw() { if (!frame) frame = requestAnimationFrame(() => { frame = 0; paint(); }); }

  function priorityColor(p) {
    const t = Math.max(0, Math.min(1, p));
    const r = Math.round(108 + (255 - 108) * t), g = Math.round(140 - (140 - 45) * t), b = Math.round(255 - (255 - 85) * t);
    return `rgb(${r},${g},${b})`;
  }
  const SEVERITY = { minor: "#e6c229", moderate: "#f28c28", severe: "#e03131" };

  function paint() {
    const c = $("map");
    const cov = S.coverage;
    const nx = cov ? cov.size_x : 24, ny = cov ? cov.size_y : 24;
    const side = Math.max(200, Math.min(c.clientWidth || 800, 1600));
    const cell = side / Math.max(nx, ny);
    if (c.width !== Math.round(cell * nx) || c.height !== Math.round(cell * ny)) {
      c.width = Math.round(cell * nx);
      c.height = Math.round(cell * ny);
    }
    const ctx = c.getContext("2d");
    const X = (x) => (x + 0.5) * cell; // cell i spans i-0.5 .. i+0.5; +y points up (north)
    const Y = (y) => c.height - (y + 0.5) * cell;
    ctx.fillStyle = "#000";
    ctx.fillRect(0, 0, c.width, c.height);
    if (cov) { // brighter = seen more recently (the reward is the steps since a cell was last seen)
      let top = 1;
      for (const col of cov.map) for (const v of col) if (v > top) top = v;
      for (let x = 0; x < nx; x++) {
        for (let y = 0; y < ny; y++) {
          const f = 1 - Math.min(1, cov.map[x][y] / top);
          ctx.fillStyle = `rgb(${Math.round(11 + 50 * f)},${Math.round(46 + 174 * f)},${Math.round(26 + 106 * f)})`;
          ctx.fillRect(x * cell, c.height - (y + 1) * cell, cell + 0.5, cell + 0.5);
        }
      }
      $("map-info").textContent = `episode ${cov.episode}, tick ${cov.tick}: ${cov.coverage_pct}% covered`;
    }
    ctx.lineWidth = Math.max(1, cell / 10);
    for (const b of S.damage) { // a building: a square, outlined, in its severity's colour
      ctx.strokeStyle = SEVERITY[b.severity] || "#888";
      ctx.fillStyle = "rgba(20,20,20,0.85)";
      ctx.fillRect(b.x * cell + cell * 0.1, c.height - (b.y + 1) * cell + cell * 0.1, cell * 0.8, cell * 0.8);
      ctx.strokeRect(b.x * cell + cell * 0.1, c.height - (b.y + 1) * cell + cell * 0.1, cell * 0.8, cell * 0.8);
    }
    ctx.strokeStyle = "#aab4c0"; // debris: a grey cross in the cell, thicker the higher it floats
    for (const [x, y, z] of S.debris) {
      ctx.lineWidth = Math.max(1, cell / 12) * (1 + z / 4);
      ctx.beginPath();
      ctx.moveTo(X(x) - cell * 0.3, Y(y) - cell * 0.3);
      ctx.lineTo(X(x) + cell * 0.3, Y(y) + cell * 0.3);
      ctx.moveTo(X(x) + cell * 0.3, Y(y) - cell * 0.3);
      ctx.lineTo(X(x) - cell * 0.3, Y(y) + cell * 0.3);
      ctx.stroke();
    }
    ctx.lineWidth = Math.max(1, cell / 8);
    for (const [, trail] of S.trails) {
      if (trail.length < 2) continue;
      ctx.strokeStyle = "rgba(79,163,255,0.5)";
      ctx.beginPath();
      trail.forEach(([x, y], i) => (i ? ctx.lineTo(X(x), Y(y)) : ctx.moveTo(X(x), Y(y))));
      ctx.stroke();
    }
    const r = Math.max(2, cell * 0.2);
    for (const s of S.survivors) { // dots (buildings are squares)
      ctx.fillStyle = priorityColor(s.priority);
      ctx.beginPath();
      ctx.arc(X(s.x), Y(s.y), r, 0, 2 * Math.PI);
      ctx.fill();
    }
    const open = new Set(S.alerts.filter((a) => a.state === "open").map((a) => a.survivor_id));
    ctx.strokeStyle = "#fff";
    ctx.lineWidth = 1.5;
    for (const s of S.survivors) {
      if (open.has(s.id) || s.id === S.selected) {
        ctx.beginPath();
        ctx.arc(X(s.x), Y(s.y), r * (s.id === S.selected ? 3 : 2), 0, 2 * Math.PI);
        ctx.stroke();
      }
    }
    ctx.fillStyle = "#4fa3ff";
    ctx.font = `${Math.max(9, cell * 0.5)}px sans-serif`;
    for (const u of S.uavs) {
      ctx.beginPath();
      ctx.arc(X(u.x), Y(u.y), Math.max(3, cell * 0.35), 0, 2 * Math.PI);
      ctx.fill();
      ctx.fillText(String(u.uav_id), X(u.x) + cell * 0.4, Y(u.y) - cell * 0.4);
    }
    $("h-uavs").textContent = `${S.uavs.filter((u) => u.status !== "lost").length} of ${S.uavs.length}`;
    $("h-survivors").textContent = String(S.survivors.length);
    c.dataset.survivors = String(S.survivors.length); // what the browser test reads
    c.dataset.uavs = String(S.uavs.length);
    c.dataset.debris = String(S.debris.length);
  }

  function pick(ev) {
    const c = $("map");
    const cov = S.coverage;
    if (!cov) return;
    const rect = c.getBoundingClientRect();
    const cell = c.width / cov.size_x;
    const px = (ev.clientX - rect.left) * (c.width / rect.width);
    const py = (ev.clientY - rect.top) * (c.height / rect.height);
    const x = px / cell - 0.5, y = (c.height - py) / cell - 0.5;
    let best = null, bestD = 1.5;
    for (const s of S.survivors) {
      const d = Math.hypot(s.x - x, s.y - y);
      if (d < bestD) { best = s; bestD = d; }
    }
    if (best) select(best.id);
  }

  // ---------- start ----------
  document.addEventListener("DOMContentLoaded", () => {
    $("login").addEventListener("submit", (ev) => {
      ev.preventDefault();
      login($("token").value.trim());
    });
    $("logout").addEventListener("click", () => logout(""));
    $("map").addEventListener("click", pick);
    window.addEventListener("resize", draw);
    const saved = sessionStorage.getItem(KEY);
    if (saved) login(saved);
  });
})();
