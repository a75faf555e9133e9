/* pitdispatch dashboard page: SSE in, map + tiles + charts + tables out. No external assets. */
"use strict";
(function () {
  const HISTORY_S = 600;
  const STATUS_COLOURS = {
    idle: "#9aa4ae", to_origin: "#4aa3ff", queued: "#ffbf3c", loading: "#b884ff",
    hauling: "#ff5a4e", dumping: "#c28a5c", offline: "#222222", unknown: "#d0d0d0",
  };
  // traffic (issue 15): the stretch a truck is cleared to drive, a truck that waits, a deadlock
  const CLEARED = "#35e0c2", WAITING = "#ff2a2a", DEADLOCK = "#ff3df0";
  const $ = (id) => document.getElementById(id);
  // hooks: the console (console.js) paints on the map (draw: f(ctx, geometry), under the routes),
  // follows the snapshots (state: f(snap), after each render) and the lock (locked: f(locked))
  // locked: true once the server said 401 (a credentials file and no login here yet), false
  // while the live view runs, null before the first answer; D.live.start()/stop() (console.js,
  // on log in and log out) open and close it
  const D = window.__dash = { snap: null, hist: [], routes: {}, events: 0, connected: false,
    locked: null, hooks: { draw: [], state: [], locked: [] } };

  // -- formatting ---------------------------------------------------------------------
  const fmtNum = (v, d = 1) => (v === null || v === undefined || !isFinite(v)) ? "–" : Number(v).toFixed(d);
  const fmtMs = (v, n) => {
    if (v === null || v === undefined || n === 0) return "–";
    return v >= 100 ? v.toFixed(0) : v >= 10 ? v.toFixed(1) : v.toFixed(2);
  };
  const fmtEta = (s) => {
    if (s === null || s === undefined) return "–";
    const r = Math.round(s), m = Math.floor(r / 60), ss = r % 60;
    return m + ":" + String(ss).padStart(2, "0");
  };
  // a route's cost over the optimum, %: small numbers matter (0.05 % is a real gap)
  const fmtGap = (v) => (v === null || v === undefined || !isFinite(v)) ? "–" :
    v >= 100 ? v.toFixed(0) : v >= 10 ? v.toFixed(1) : v.toFixed(2);
  const METHODS = ["search", "field", "landmarks"];  // display order; others follow
  const byMethod = (plans) => METHODS.filter((k) => k in plans).concat(
    Object.keys(plans).filter((k) => !METHODS.includes(k)).sort());
  const fmtTime = (t) => t ? new Date(t * 1000).toLocaleTimeString([], { hour12: false }) : "–";
  const fmtAge = (now, t) => t ? Math.max(0, Math.round(now - t)) + " s" : "–";
  const esc = (s) => String(s === null || s === undefined ? "" : s).replace(/[&<>"]/g,
    (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" }[c]));
  // a long id keeps its end (where ids differ: "…05-00013"); the whole id is the tooltip
  const shortId = (id) => (id && id.length > 12 ? "…" + id.slice(-9) : id);
  D.fmt = { esc, eta: fmtEta };  // for console.js

  function setTile(id, text, value, sub, cls, title) {
    const el = $(id);
    el.textContent = text;
    if (title) el.title = title; else el.removeAttribute("title");  // else the tile's own
    el.dataset.value = (value === null || value === undefined) ? "" : String(value);
    el.classList.toggle("small", text.length > 12);
    $(id + "-sub").textContent = sub || "";
    const tile = el.parentElement;
    tile.classList.toggle("stale", cls === "stale");
    tile.classList.toggle("alert", cls === "alert");
  }

  // -- map ----------------------------------------------------------------------------
  const img = $("terrain"), canvas = $("map");
  function mapGeometry() {
    const t = D.snap && D.snap.terrain;
    if (!t || !img.complete || !img.naturalWidth) return null;
    const [xmin, xmax, ymin, ymax] = t.extent;
    const w = img.clientWidth, h = img.clientHeight;
    return {
      w, h,
      px: (x) => (x - xmin) / (xmax - xmin) * w,
      py: (y) => (ymax - y) / (ymax - ymin) * h,
      // back from canvas pixels (CSS px from the canvas's top left) to world metres
      wx: (X) => xmin + X / w * (xmax - xmin),
      wy: (Y) => ymax - Y / h * (ymax - ymin),
      mPerPx: (xmax - xmin) / w,
    };
  }
  D.geometry = mapGeometry;
  D.redraw = () => { if (D.snap) drawMap(); };

  // the point ``s`` metres along a route, between its (thinned) points: ``along_m`` holds the
  // metres at each one, counted as TruckState.distance_m and Clearance.until_m count them
  function pointAt(r, s) {
    const pts = r.points, m = r.along_m;
    let i = 1;
    while (i < m.length - 1 && m[i] < s) i++;
    const t = m[i] > m[i - 1] ? Math.min(1, Math.max(0, (s - m[i - 1]) / (m[i] - m[i - 1]))) : 1;
    return [pts[i - 1][0] + t * (pts[i][0] - pts[i - 1][0]), pts[i - 1][1] + t * (pts[i][1] - pts[i - 1][1])];
  }
  // a truck's cleared stretch in world metres: its route from where it is to the clearance's
  // stop; a straight line to the stop when the page has not got that route (or it is older)
  function clearedStretch(t) {
    const c = t.clearance, r = D.routes[c.route_id];
    const stop = [c.stop[0], c.stop[1]];
    if (!r || r.revision !== c.revision || !r.along_m || r.along_m.length !== r.points.length ||
        r.points.length < 2) return [[t.x, t.y], stop];
    const total = r.along_m[r.along_m.length - 1];
    const from = (t.route_id === c.route_id && t.distance_m !== null && t.distance_m !== undefined) ?
      t.distance_m : (t.route_id === c.route_id && t.progress !== null ? t.progress * total : null);
    if (from === null) return [[t.x, t.y], stop];
    const out = [pointAt(r, from)];
    r.along_m.forEach((m, i) => { if (m > from && m < c.until_m) out.push(r.points[i]); });
    out.push(stop);
    return out;
  }
  const waitText = (t) => {
    const c = t.clearance;
    if (!c) return "";
    const lines = [t.truck_id + (t.waiting ? " waits for " + c.waiting_for : c.waiting_for ?
      " stops short of " + c.waiting_for : " cleared to its stop") + ` (${fmtNum(c.until_m, 0)} m along)`];
    if (c.holds.length) lines.push("holds " + c.holds.join(", "));
    if (c.deadlock.length) lines.push("deadlock: " + c.deadlock.join(" → "));
    return lines.join("\n");
  };

  function drawMap() {
    const g = mapGeometry();
    if (!g) return;
    const dpr = window.devicePixelRatio || 1;
    canvas.style.left = img.offsetLeft + "px";
    canvas.style.top = img.offsetTop + "px";
    canvas.style.width = g.w + "px";
    canvas.style.height = g.h + "px";
    if (canvas.width !== Math.round(g.w * dpr) || canvas.height !== Math.round(g.h * dpr)) {
      canvas.width = Math.round(g.w * dpr);
      canvas.height = Math.round(g.h * dpr);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, g.w, g.h);
    const snap = D.snap;
    for (const paint of D.hooks.draw) paint(ctx, g);
    // locations
    ctx.font = "11px DejaVu Sans, sans-serif";
    for (const [name, [x, y]] of Object.entries(snap.terrain.locations || {})) {
      const X = g.px(x), Y = g.py(y);
      ctx.beginPath(); ctx.moveTo(X, Y - 6); ctx.lineTo(X + 5, Y + 4); ctx.lineTo(X - 5, Y + 4); ctx.closePath();
      ctx.fillStyle = "#111"; ctx.fill(); ctx.strokeStyle = "#fff"; ctx.lineWidth = 1; ctx.stroke();
      ctx.fillStyle = "rgba(255,255,255,0.8)";
      const tw = ctx.measureText(name).width;
      ctx.fillRect(X + 6, Y - 16, tw + 6, 14);
      ctx.fillStyle = "#111"; ctx.fillText(name, X + 9, Y - 5);
    }
    // routes: the leg being driven solid, the task's other leg dashed
    const trucks = snap.trucks || [];
    const driving = new Set(trucks.map((t) => t.route_id).filter(Boolean));
    for (const r of Object.values(D.routes)) {
      const truck = trucks.find((t) => t.truck_id === r.truck_id);
      const colour = truck ? STATUS_COLOURS[truck.status] || "#fff" : "#fff";
      const active = driving.has(r.route_id);
      ctx.beginPath();
      r.points.forEach(([x, y], i) => { if (i === 0) ctx.moveTo(g.px(x), g.py(y)); else ctx.lineTo(g.px(x), g.py(y)); });
      ctx.setLineDash(active ? [] : [4, 4]);
      ctx.lineWidth = active ? 2.5 : 1.2;
      ctx.strokeStyle = active ? colour : "rgba(255,255,255,0.55)";
      ctx.stroke();
    }
    ctx.setLineDash([]);
    // clearances: the stretch each truck may drive now, over its route, and a bar at the stop
    let cleared = 0;
    for (const t of trucks) {
      if (!t.clearance || t.x === null || t.x === undefined) continue;
      const line = clearedStretch(t);
      ctx.beginPath();
      line.forEach(([x, y], i) => { if (i === 0) ctx.moveTo(g.px(x), g.py(y)); else ctx.lineTo(g.px(x), g.py(y)); });
      ctx.lineWidth = 4; ctx.strokeStyle = "rgba(0,0,0,0.45)"; ctx.stroke();  // dark edge: seen on any ground
      ctx.lineWidth = 2.5; ctx.strokeStyle = CLEARED; ctx.stroke();
      const SX = g.px(t.clearance.stop[0]), SY = g.py(t.clearance.stop[1]);
      ctx.fillStyle = t.clearance.waiting_for ? WAITING : CLEARED;
      ctx.strokeStyle = "#111"; ctx.lineWidth = 1;
      ctx.fillRect(SX - 4, SY - 4, 8, 8); ctx.strokeRect(SX - 4, SY - 4, 8, 8);
      cleared++;
    }
    // trucks (a red ring: waits for what its clearance names; magenta: on a cycle of waits)
    const drawn = {}, waiting = {};
    for (const t of trucks) {
      if (t.x === null || t.x === undefined) continue;
      const X = g.px(t.x), Y = g.py(t.y);
      drawn[t.truck_id] = [Math.round(X * 10) / 10, Math.round(Y * 10) / 10];
      const c = t.clearance, stuck = c && c.deadlock.length > 0;
      if (t.waiting || stuck) {
        ctx.beginPath(); ctx.arc(X, Y, 11, 0, 2 * Math.PI);
        ctx.lineWidth = 2.5; ctx.strokeStyle = stuck ? DEADLOCK : WAITING; ctx.stroke();
      }
      ctx.beginPath(); ctx.arc(X, Y, 7, 0, 2 * Math.PI);
      ctx.fillStyle = STATUS_COLOURS[t.status] || "#fff"; ctx.fill();
      ctx.lineWidth = t.loaded ? 3 : 1.5; ctx.strokeStyle = t.loaded ? "#ffe08a" : "#fff"; ctx.stroke();
      ctx.fillStyle = "#fff"; ctx.font = "bold 10px DejaVu Sans, sans-serif";
      ctx.fillText(t.truck_id.replace(/^truck-/, "T"), X + 12, Y + 4);
      if (t.waiting) {
        waiting[t.truck_id] = c.waiting_for;
        const label = "waits " + c.waiting_for;
        ctx.font = "10px DejaVu Sans, sans-serif";
        ctx.fillStyle = "rgba(0,0,0,0.7)";
        ctx.fillRect(X + 11, Y + 7, ctx.measureText(label).width + 4, 12);
        ctx.fillStyle = "#ffb3b3"; ctx.fillText(label, X + 13, Y + 17);
      }
    }
    canvas.dataset.positions = JSON.stringify(drawn);
    canvas.dataset.trucks = String(Object.keys(drawn).length);
    canvas.dataset.clearances = String(cleared);
    canvas.dataset.waiting = JSON.stringify(waiting);
  }
  // a truck's clearance as the map's tooltip when the pointer is on it (the canvas itself
  // lets the pointer through to the picture, except while a closure is drawn)
  $("mapbox").addEventListener("mousemove", (e) => {
    const g = mapGeometry(), box = canvas.getBoundingClientRect();
    let text = "";
    if (g && D.snap) {
      const X = e.clientX - box.left, Y = e.clientY - box.top;
      for (const t of D.snap.trucks) {
        if (!t.clearance || t.x === null || t.x === undefined) continue;
        if (Math.hypot(g.px(t.x) - X, g.py(t.y) - Y) <= 12) { text = waitText(t); break; }
      }
    }
    if (canvas.parentElement.title !== text) canvas.parentElement.title = text;
  });
  img.addEventListener("load", drawMap);
  window.addEventListener("resize", () => { drawMap(); resizeCharts(); });
  // the console below the map can change height (a login form shown, closures listed): the
  // picture is resized then with no window resize, and the canvas must follow it
  if (window.ResizeObserver) new ResizeObserver(() => D.redraw()).observe(img);

  function drawLegend() {
    $("legend").innerHTML = Object.entries(STATUS_COLOURS).map(([s, c]) =>
      `<span><span class="sw" style="background:${c}"></span>${s.replace("_", " ")}</span>`).join("") +
      `<span><span class="sw" style="background:#777;border:2px solid #ffe08a"></span>loaded</span>` +
      `<span class="muted">solid: leg driven · dashed: next leg</span>` +
      `<span><span class="ln" style="border-color:${CLEARED}"></span>cleared to the stop ▪</span>` +
      `<span title="its clearance stops it short of a lane or junction another truck holds; hover the truck for which">` +
      `<span class="sw ring" style="border-color:${WAITING}"></span>waiting</span>` +
      `<span><span class="sw ring" style="border-color:${DEADLOCK}"></span>deadlock</span>`;
  }

  // -- charts (uPlot) -------------------------------------------------------------------
  const charts = {};
  function makeChart(id, series, yLabel) {
    const el = $(id);
    const opts = {
      width: Math.max(200, el.clientWidth), height: 100,
      legend: { show: false },
      cursor: { show: false },
      scales: { x: { time: true }, y: { range: (u, lo, hi) => [0, Math.max(hi || 0, 1) * 1.1] } },
      axes: [
        { stroke: "#8a98a8", grid: { stroke: "#26303b" }, ticks: { stroke: "#26303b" } },
        { stroke: "#8a98a8", grid: { stroke: "#26303b" }, ticks: { stroke: "#26303b" }, label: yLabel, size: 50 },
      ],
      series: [{}].concat(series.map(([label, colour, dash]) =>
        ({ label, stroke: colour, width: 1.6, dash: dash || undefined, spanGaps: false, points: { show: false } }))),
    };
    charts[id] = { plot: new uPlot(opts, [[]].concat(series.map(() => [])), el), series };
    const legend = document.createElement("div");  // our own one-line legend: a fixed height
    legend.className = "chart-legend";
    legend.innerHTML = series.map(([label, colour, dash]) =>
      `<span><span class="key${dash ? " dashed" : ""}" style="border-color:${colour}"></span>${label}</span>`).join("");
    el.parentElement.appendChild(legend);
  }
  function resizeCharts() {
    for (const [id, c] of Object.entries(charts)) {
      // the panel's height is set by the page grid; the chart gets what title and legend leave
      // the panel's height is set by the page grid; the chart gets what title and legend leave
      const el = $(id), panel = el.parentElement, width = Math.max(200, panel.clientWidth - 18);
      const h = panel.clientHeight - panel.querySelector(".panel-title").offsetHeight -
        panel.querySelector(".chart-legend").offsetHeight - 16;
      c.plot.setSize({ width, height: Math.max(60, h) });
    }
  }
  function updateCharts() {
    const h = D.hist;
    const t = h.map((p) => p.t);
    const col = (k) => h.map((p) => (p[k] === undefined ? null : p[k]));
    charts["chart-latency"].plot.setData([t, col("plan_p50"), col("plan_p95"), col("plan_p99"), col("e2e_p95"), col("e2e_p99")]);
    charts["chart-throughput"].plot.setData([t, col("routes_per_s"), col("requests_per_s"), col("queue_depth")]);
  }

  // -- tiles, header, tables --------------------------------------------------------------------
  function render() {
    const s = D.snap;
    $("site").textContent = "site " + s.site + (s.terrain ? " · " + s.terrain.name : "");
    $("clock").textContent = fmtTime(s.now);
    const alive = s.dispatchers.filter((d) => d.alive);
    const disp = $("disp");
    if (alive.length) {
      disp.textContent = alive.length + " dispatcher" + (alive.length > 1 ? "s" : "") + " online: " + alive.map((d) => d.dispatcher_id).join(", ");
      disp.className = "pill " + (s.stale ? "pill-wait" : "pill-ok");
    } else {
      disp.textContent = s.ever_online ? "dispatcher offline" : "no dispatcher yet";
      disp.className = "pill " + (s.ever_online ? "pill-bad" : "pill-wait");
    }
    const banner = $("banner");
    if (!s.online && s.ever_online) {
      banner.hidden = false; banner.className = "";
      banner.textContent = `Dispatcher offline since ${fmtTime(s.offline_since)} (${fmtAge(s.now, s.offline_since)}): ` +
        "no routes are being planned; trucks show their last reported state.";
    } else if (!s.online) {
      banner.hidden = false; banner.className = "stale";
      banner.textContent = "Waiting for a dispatcher on " + s.prefix + "/" + s.site + " …";
    } else if (s.stale) {
      banner.hidden = false; banner.className = "stale";
      banner.textContent = "Dispatcher alive but no metrics for a few seconds (busy or hung?)";
    } else {
      banner.hidden = true;
    }
    const gaps = s.gaps || [];
    $("lastgap").textContent = gaps.length ? `last outage ${fmtTime(gaps[gaps.length - 1][0])}–${fmtTime(gaps[gaps.length - 1][1])} (${Math.round(gaps[gaps.length - 1][1] - gaps[gaps.length - 1][0])} s)` : "";
    const m = s.metrics;
    if (s.terrain && img.dataset.version !== s.terrain.version) {  // the map follows updates
      img.dataset.version = s.terrain.version;
      img.src = img.dataset.src + "?v=" + encodeURIComponent(s.terrain.version);
    } else if (!s.terrain && !img.hasAttribute("src")) {
      img.src = img.dataset.src;  // no terrain in the snapshot: the server's answer decides
    }
    const mapv = s.terrain ? s.terrain.version : null;
    const served = m ? m.terrain_version : mapv;
    $("terrainv").textContent = served ? "terrain " + served + (mapv && mapv !== served ? " (map: " + mapv + ")" : "") : "";
    const stale = m ? "" : "stale";
    if (m) {
      setTile("tile-routes", fmtNum(m.routes_per_s, 2), m.routes_per_s, `${m.routes_published} published · req ${fmtNum(m.requests_per_s, 2)}/s`);
      const p = m.plan_ms, e = m.e2e_ms;
      setTile("tile-plan", `${fmtMs(p.p50, p.count)} / ${fmtMs(p.p95, p.count)} / ${fmtMs(p.p99, p.count)}`, p.count ? p.p95 : null, `ms · ${p.count} plans in 60 s`);
      setTile("tile-e2e", `${fmtMs(e.p50, e.count)} / ${fmtMs(e.p95, e.count)} / ${fmtMs(e.p99, e.count)}`, e.count ? e.p95 : null, e.count ? `ms · ${e.count} replies in 60 s` : "no route requests in 60 s (tasks are not timed here)");
      setTile("tile-cache", m.cache_hit_rate === null ? "–" : (100 * m.cache_hit_rate).toFixed(1) + " %", m.cache_hit_rate,
        `${m.cache_hits} hits · ${m.cache_misses} misses`);
      setTile("tile-queue", String(m.queue_depth), m.queue_depth, `plans in flight · ${m.workers} workers`);
      const errs = Object.entries(m.errors).filter(([, n]) => n > 0);
      setTile("tile-errors", String(m.errors_total), m.errors_total,
        errs.length ? errs.map(([c, n]) => `${c} ${n}`).join(" · ") : "none since start", m.errors_total > 0 ? "alert" : "");
      setTile("tile-tasks", String(m.tasks_active), m.tasks_active,
        Object.entries(s.task_counts).map(([k, n]) => `${k} ${n}`).join(" · "));
      renderQuality(m, s.dispatchers.filter((d) => m.dispatchers.includes(d.dispatcher_id)));
    } else {
      for (const id of ["tile-routes", "tile-plan", "tile-e2e", "tile-cache", "tile-queue", "tile-errors", "tile-tasks",
        "tile-gap", "tile-plans", "tile-fields"]) {
        setTile(id, "–", null, "no live dispatcher", stale);
      }
    }
    const known = s.trucks.length;
    setTile("tile-trucks", String(s.trucks_alive), s.trucks_alive,
      `of ${known} seen` + (m ? ` · dispatcher sees ${m.trucks_alive_reported}` : ""), s.trucks_alive < known ? "alert" : "");
    const tr = s.traffic;
    $("mapinfo").textContent = !tr || !tr.cleared ? "" : `${tr.cleared} cleared · ${tr.waiting} waiting` +
      (tr.deadlocked ? ` · deadlock: ${tr.deadlock.join(", ")}` : "");
    $("mapinfo").classList.toggle("alert", !!(tr && tr.deadlocked));
    renderTrucks(s);
    renderTasks(s);
    drawMap();
  }

  // route quality: gap to the optimum, plans by method, distance fields (None: not reported,
  // e.g. by a dispatcher older than these figures); per dispatcher in the value's tooltip
  function renderQuality(m, disps) {
    const per = (f) => disps.length > 1 ? disps.map((d) => d.dispatcher_id + ": " + (d.quality ? f(d.quality) : "–")).join("\n") : "";
    const gapText = (g) => !g ? "not reported" : g.count ? `${fmtGap(g.p50)} / ${fmtGap(g.p95)} % (${g.count} routes)` : "no known optimum";
    const plansText = (q) => !q.plans ? "not reported" : byMethod(q.plans).map((k) => `${k} ${q.plans[k]}`).join(" · ") || "none yet";
    const fmtMb = (mb) => fmtNum(mb, mb < 10 ? 2 : 1) + " MB";
    const fieldsText = (q) => !q.fields ? "not reported" : `${q.fields.ready} / ${q.fields.pending} · ${fmtMb(q.fields.mb)}`;
    const g = m.gap_pct;
    if (!g) {
      setTile("tile-gap", "–", null, "not reported by the dispatcher", "stale");
    } else {
      setTile("tile-gap", g.count ? `${fmtGap(g.p50)} / ${fmtGap(g.p95)} %` : "–", g.count ? g.p95 : null,
        g.count ? `over ${g.count} routes in 60 s` : "no known optimum in 60 s",
        "", per((q) => gapText(q.gap_pct)));
    }
    if (!m.plans) {
      setTile("tile-plans", "–", null, "not reported by the dispatcher", "stale");
    } else {
      const total = m.plans_total, exact = (m.plans.field || 0) + (m.plans.landmarks || 0);
      setTile("tile-plans", byMethod(m.plans).map((k) => `${k} ${m.plans[k]}`).join(" · ") || "0", total,
        total ? `${total} since start · ${(100 * exact / total).toFixed(0)} % from distance fields (exact)` : "no plans yet",
        "", per(plansText));
    }
    const f = m.fields;
    if (!f) {
      setTile("tile-fields", "–", null, "not reported by the dispatcher", "stale");
    } else {
      setTile("tile-fields", `${f.ready} / ${f.pending}`, f.ready, `ready / pending · ${fmtMb(f.mb)}`,
        "", per(fieldsText));
    }
  }

  function renderTrucks(s) {
    $("truckcount").textContent = `(${s.trucks.length})`;
    $("trucks").tBodies[0].innerHTML = s.trucks.map((t) => {
      const colour = STATUS_COLOURS[t.status] || "#fff";
      const load = t.loaded ? `${fmtNum(t.payload_t, 0)} t` : "empty";
      return `<tr data-truck="${esc(t.truck_id)}"${t.waiting ? ` data-waiting="${esc(t.clearance.waiting_for)}"` : ""}>` +
        `<td>${esc(t.truck_id)}</td>` +
        `<td title="${esc(waitText(t))}"><span class="dot" style="background:${colour}"></span>${esc(t.status)}</td>` +
        `<td>${t.status === "unknown" ? "–" : load}</td><td class="id" title="${esc(t.task_id || "")}">${esc(shortId(t.task_id) || "–")}</td><td>${esc(t.leg || "–")}</td>` +
        // the method goes in the tooltip: as text it would push ETA and km/h off a 1600 px screen
        `<td class="num gap" data-method="${esc(t.method || "")}" title="${t.method ? "planned by " + esc(t.method) : ""}">` +
        `${fmtGap(t.gap_pct)}</td>` +
        `<td class="num">${t.progress === undefined || t.progress === null ? "–" : Math.round(100 * t.progress) + " %"}</td>` +
        `<td class="num">${fmtEta(t.eta_s)}</td><td class="num">${t.speed_mps === undefined ? "–" : fmtNum(3.6 * t.speed_mps, 0)}</td></tr>`;
    }).join("");
  }

  // the task rows are patched cell by cell, not rewritten: a cancel button under the pointer
  // must survive the next state event (the age column changes every second)
  function renderTasks(s) {
    const counts = s.task_counts, total = Object.values(counts).reduce((a, b) => a + b, 0);
    $("taskcount").textContent = `(${total} known; active first)`;
    const body = $("tasks").tBodies[0];
    s.tasks.forEach((t, i) => {
      const active = t.status !== "done" && t.status !== "failed";
      const cells = [
        ["id", t.task_id, esc(shortId(t.task_id))], ["", "", esc(t.status)], ["", "", esc(t.truck_id || "–")],
        ["num", "", fmtEta(t.eta_s)], ["num", "", fmtAge(s.now, t.updated_at)],
        // a finished task's error code, or an active task's cancel button (console.js acts on it)
        active ? ["act", "", `<button type="button" class="cancel" data-task="${esc(t.task_id)}" title="cancel task ${esc(t.task_id)}">cancel</button>`]
          : ["", t.error ? t.error.message : "", esc(t.error ? t.error.code : "")],
      ];
      let row = body.rows[i];
      if (!row) { row = body.insertRow(); for (let k = 0; k < cells.length; k++) row.insertCell(); }
      row.className = "st-" + t.status;
      row.dataset.task = t.task_id;
      cells.forEach(([cls, title, html], k) => {  // title: a DOM property, so not escaped
        const td = row.cells[k];
        if (td.className !== cls) td.className = cls;
        if (td.title !== title) td.title = title;
        if (td._html !== html) { td.innerHTML = html; td._html = html; }
      });
    });
    while (body.rows.length > s.tasks.length) body.deleteRow(-1);
  }

  // -- the stream --------------------------------------------------------------------------
  // With a credentials file the server answers /api/state, /events and /terrain.png 401 until
  // this browser logs in: the page then shows no site, only the console's login. start() asks
  // /api/state first (an EventSource never tells why it failed); stop() closes the stream and
  // clears what was shown.
  const conn = $("conn");
  const TILES = ["tile-routes", "tile-plan", "tile-e2e", "tile-cache", "tile-queue", "tile-errors",
    "tile-trucks", "tile-tasks", "tile-gap", "tile-plans", "tile-fields"];
  let es = null, run = 0, retry = null;
  const setConn = (text, cls) => { conn.textContent = text; conn.className = "pill " + cls; };

  function setLocked(locked) {
    const was = D.locked;
    D.locked = locked;
    const banner = $("banner");
    if (locked) {
      clearView();  // what an ended login showed goes with it
      setConn("not logged in", "pill-wait");
      banner.hidden = false; banner.className = "locked";
      banner.textContent = "log in to see the site (the login is in the console under the map)";
    } else if (banner.className === "locked") {
      banner.hidden = true; banner.className = "";
    }
    if (was !== locked) for (const f of D.hooks.locked) f(locked);
  }

  // wait: ms before the stream is opened again (after one the server refused)
  async function start(wait) {
    if (D.live.running) return;
    D.live.running = true;
    const mine = ++run;
    setConn("connecting", "pill-wait");
    let status = 0;
    try {
      status = (await fetch("/api/state", { method: "HEAD", credentials: "same-origin",
        cache: "no-store" })).status;
    } catch (e) {
      status = 0;  // the server is away: the stream retries on its own
    }
    if (mine !== run) return;  // stopped meanwhile
    if (status === 401) { D.live.running = false; setLocked(true); return; }
    setLocked(false);
    if (wait) retry = setTimeout(() => { retry = null; if (mine === run) connect(mine); }, wait);
    else connect(mine);
  }

  function stop() {
    run++;  // a start in flight is void
    if (retry) { clearTimeout(retry); retry = null; }
    if (es) { es.close(); es = null; }
    D.live.running = false;
    D.connected = false;
    setConn("stopped", "pill-wait");
    clearView();
  }
  D.live = { running: false, start: () => start(0), stop };

  function clearView() {
    D.snap = null; D.hist = []; D.routes = {};
    $("site").textContent = "site ?";
    for (const id of ["terrainv", "lastgap", "clock", "truckcount", "taskcount", "mapinfo"]) $(id).textContent = "";
    const disp = $("disp");
    disp.textContent = "no dispatcher yet"; disp.className = "pill pill-wait";
    if ($("banner").className !== "locked") $("banner").hidden = true;
    for (const id of TILES) setTile(id, "–", null, "");
    $("trucks").tBodies[0].innerHTML = "";
    $("tasks").tBodies[0].innerHTML = "";
    updateCharts();
    img.removeAttribute("src");
    delete img.dataset.version;
    canvas.getContext("2d").clearRect(0, 0, canvas.width, canvas.height);
    canvas.dataset.positions = "{}";
    canvas.dataset.trucks = "0";
    canvas.dataset.clearances = "0";
    canvas.dataset.waiting = "{}";
  }

  function connect(mine) {
    const src = es = new EventSource("/events");
    const mineNow = () => es === src && mine === run;
    src.onopen = () => { if (!mineNow()) return; D.connected = true; D.hist = []; setConn("live", "pill-ok"); };
    src.onerror = () => {
      if (!mineNow()) return;
      D.connected = false; setConn("reconnecting", "pill-bad");
      // the server answered, but not with a stream (401: a logout, an expired session): the
      // browser gives up on such an answer, so ask again why, and open it again if allowed
      if (src.readyState === EventSource.CLOSED) {
        es = null; D.live.running = false;
        start(2000);
      }
    };
    src.addEventListener("state", (e) => {
      if (!mineNow()) return;
      D.snap = JSON.parse(e.data); D.events++; render();
      for (const follow of D.hooks.state) follow(D.snap);
    });
    src.addEventListener("history", (e) => {
      if (!mineNow()) return;
      const pts = JSON.parse(e.data);
      const last = D.hist.length ? D.hist[D.hist.length - 1].seq : 0;
      for (const p of pts) if (p.seq > last) D.hist.push(p);
      const cutoff = (D.hist.length ? D.hist[D.hist.length - 1].t : 0) - HISTORY_S;
      while (D.hist.length && D.hist[0].t < cutoff) D.hist.shift();
      updateCharts();
    });
    src.addEventListener("routes", (e) => { if (!mineNow()) return; D.routes = JSON.parse(e.data); if (D.snap) drawMap(); });
  }

  drawLegend();
  makeChart("chart-latency", [["plan p50", "#7fd1ff"], ["plan p95", "#4aa3ff"], ["plan p99", "#1f5fbf"],
    ["e2e p95", "#ffb454", [5, 3]], ["e2e p99", "#ff7a3c", [5, 3]]], "ms");
  makeChart("chart-throughput", [["routes/s", "#2fb36d"], ["requests/s", "#e0d34a"], ["queue depth", "#e04848", [4, 3]]], "per s");
  resizeCharts();
  start(0);
})();
