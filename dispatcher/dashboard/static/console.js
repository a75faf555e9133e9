/* pitdispatch dashboard console: log in, create and cancel tasks, close and reopen areas on the
   map, through the HTTP API at /api/v1 (dispatcher/dashboard/api.py). Every answer, good or bad,
   is said in words in #console-log. On a read-only dashboard (no credentials file, or no API at
   all) the controls stay and say the refusal. With a credentials file the live view itself needs
   a login: until then the login is all the page shows, and a login (a logout) starts (stops)
   the view through window.__dash.live. Loaded after dashboard.js: it paints on the map and
   follows the snapshots and the lock through window.__dash.hooks. */
"use strict";
(function () {
  const D = window.__dash;
  const $ = (id) => document.getElementById(id);
  const API = "/api/v1";
  const LOG_MAX = 50, FOLLOW_MAX = 20;
  const { esc, eta } = D.fmt;
  const natural = (a, b) => a.localeCompare(b, undefined, { numeric: true });
  const round1 = (v) => Math.round(v * 10) / 10;
  // what tests (and a curious operator's devtools) read; the CSRF token is not in it
  const C = D.console = {
    api: null,       // true: the API answers; false: none is mounted (a read-only dashboard)
    session: null,   // {name, role, kind}, or null: not logged in
    log: [],         // every message said, oldest first: {t, action, ok, text, code, ...}
    last: null,      // the newest of them
    closures: [],    // circles closed from this page: {n, x, y, r (world m), state, update_id, version}
    mode: false,     // "close an area": the next drag on the map closes a circle
    drag: null,      // the circle being dragged: {x, y, r} in world metres
    followed: {},    // task id -> the last status said, for tasks made or cancelled here
    trucks: [],      // the ids in the truck list
    pending: 0,      // API requests in flight
  };
  let csrf = null;   // the session's X-CSRF-Token: kept in this closure only, never stored
  let closureSeq = 0;

  // -- the API ------------------------------------------------------------------------------
  // Resolves to {ok, status, data} or {ok: false, status, error: {code, message, field}, noApi};
  // never rejects: a network failure is an error in words too.
  async function call(method, path, body) {
    const headers = { Accept: "application/json" };
    if (body !== undefined) headers["Content-Type"] = "application/json";
    if (csrf && method !== "GET") headers["X-CSRF-Token"] = csrf;
    C.pending++;
    try {
      const res = await fetch(API + path, {
        method, headers, credentials: "same-origin", cache: "no-store",
        body: body === undefined ? undefined : JSON.stringify(body),
      });
      const text = await res.text();
      let data = null;
      try { data = text ? JSON.parse(text) : null; } catch (e) { data = null; }
      if (res.ok) return { ok: true, status: res.status, data };
      if (data && typeof data.message === "string") {
        return { ok: false, status: res.status, error: data };
      }
      if (res.status === 404 || res.status === 405) {  // the router's, not the API's: no API
        return { ok: false, status: res.status, noApi: true, error: { code: "not_found",
          message: "this dashboard has no console API: it is read-only" } };
      }
      return { ok: false, status: res.status, error: { code: "http_" + res.status,
        message: `the dashboard answered HTTP ${res.status} ${res.statusText}`.trim() } };
    } catch (e) {
      return { ok: false, status: 0, error: { code: "unavailable",
        message: "the dashboard did not answer (" + (e && e.message ? e.message : e) + ")" } };
    } finally {
      C.pending--;
    }
  }

  // while a request runs its button is disabled: one click, one request
  async function busy(button, run) {
    button.disabled = true;
    try { return await run(); } finally { button.disabled = false; }
  }

  const errText = (r) => {
    const e = r.error;
    return e.field && !e.message.includes(e.field) ? `${e.message} (${e.field})` : e.message;
  };

  // -- messages -----------------------------------------------------------------------------
  // ok: true (done), false (refused or failed), null (news, e.g. a task's next status)
  function say(action, ok, text, extra) {
    const entry = Object.assign({ t: Date.now() / 1000, action, ok, text }, extra || {});
    C.log.push(entry);
    if (C.log.length > LOG_MAX) C.log.shift();
    C.last = entry;
    const box = $("console-log"), line = document.createElement("div");
    line.className = "msg " + (ok === true ? "msg-ok" : ok === false ? "msg-err" : "msg-info");
    line.dataset.action = action;
    if (entry.code) line.title = "code " + entry.code;
    const clock = new Date().toLocaleTimeString([], { hour12: false });
    line.textContent = `${clock} ${action}: ${text}`;
    box.prepend(line);  // newest on top
    while (box.children.length > LOG_MAX) box.lastChild.remove();
  }
  const refused = (action, r, prefix) => {
    say(action, false, (prefix ? prefix + ": " : "") + errText(r),
      { code: r.error.code, status: r.status });
    if (r.noApi && C.api !== false) { C.api = false; renderSession(); }
    if (r.status === 401 || (r.status === 403 && /CSRF/.test(r.error.message))) whoami();
  };

  // -- who am I -----------------------------------------------------------------------------
  function setSession(s) {
    C.session = s ? { name: s.name, role: s.role, kind: s.kind } : null;
    csrf = s && s.csrf_token ? s.csrf_token : null;
    renderSession();
  }

  function renderSession() {
    const s = C.session, who = $("whoami");
    let text;
    if (C.api === false) text = "no console on this dashboard: it is read-only";
    else if (C.api === null) text = "checking who you are…";
    else if (!s) text = D.locked ? "not logged in: log in to see the site" : "not logged in: log in to act";
    else if (s.kind === "anonymous") text = "anonymous viewer: no credentials file, so actions are off";
    else text = `${s.name} · ${s.role}` + (s.role === "operator" ? "" : " (reads only)");
    who.textContent = text;
    who.dataset.role = s ? s.role : "";
    who.dataset.name = s ? s.name : "";
    const user = !!s && s.kind !== "anonymous";
    $("login-form").hidden = C.api === false || user || (!!s && s.kind === "anonymous");
    $("logout").hidden = !user;
  }

  async function whoami() {
    const r = await call("GET", "/session");
    if (r.ok) {
      C.api = true;
      setSession(r.data);
    } else {
      if (r.noApi) C.api = false;
      else if (r.status !== 0) C.api = true;
      setSession(null);
      if (r.status !== 401 && !r.noApi) say("session", false, errText(r), { code: r.error.code });
    }
    refreshTrucks();
  }

  $("login-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const name = $("login-name").value.trim(), password = $("login-password").value;
    const r = await busy($("login"), () => call("POST", "/session", { name, password }));
    $("login-password").value = "";
    if (!r.ok) { refused("log in", r); return; }
    C.api = true;
    setSession(r.data);
    say("log in", true, `logged in as ${r.data.name} (${r.data.role})`);
    refreshTrucks();
    D.live.start();  // the live view, if it waited for this login (else it runs already)
  });

  $("logout").addEventListener("click", async () => {
    const was = C.session ? C.session.name : "";
    const r = await busy($("logout"), () => call("DELETE", "/session"));
    if (!r.ok) { refused("log out", r); return; }
    setSession(null);
    say("log out", true, `${was} logged out`);
    D.live.stop();  // the view was this login's: gone with it
    D.live.start();  // ... unless the site is open to all (then it comes back)
    whoami();  // anonymous again, or not logged in
  });

  // -- the lists: named locations (the snapshot's terrain), trucks (the API's and the seen) ------
  let locationsKey = null;
  function renderLocations(snap) {
    const names = snap.terrain ? Object.keys(snap.terrain.locations || {}).sort(natural) : [];
    const key = names.join("\n");
    if (key === locationsKey) return;  // rebuilt only when they change: an open list stays open
    locationsKey = key;
    [["task-origin", 0], ["task-destination", 1]].forEach(([id, pick]) => {
      const sel = $(id), was = sel.value;
      sel.innerHTML = names.map((n) => `<option value="${esc(n)}">${esc(n)}</option>`).join("");
      sel.value = names.includes(was) ? was : names[Math.min(pick, names.length - 1)] || "";
    });
  }

  let apiTrucks = [];
  async function refreshTrucks() {
    if (!C.session) { renderTrucks(); return; }  // not logged in (or no API): it would be refused
    const r = await call("GET", "/trucks");
    if (r.ok && Array.isArray(r.data)) apiTrucks = r.data.map((t) => t.truck_id);
    renderTrucks();
  }
  function renderTrucks() {
    const seen = D.snap ? D.snap.trucks.map((t) => t.truck_id) : [];
    const ids = [...new Set(apiTrucks.concat(seen))].sort(natural);
    if (ids.join("\n") === C.trucks.join("\n")) return;
    C.trucks = ids;
    const sel = $("task-truck"), was = sel.value;
    sel.innerHTML = `<option value="">any</option>` +
      ids.map((t) => `<option value="${esc(t)}">${esc(t)}</option>`).join("");
    sel.value = ids.includes(was) ? was : "";
  }

  // -- tasks ----------------------------------------------------------------------------------
  function follow(task_id, status) {
    C.followed[task_id] = status;
    const ids = Object.keys(C.followed);
    if (ids.length > FOLLOW_MAX) delete C.followed[ids[0]];
  }

  // a task made here is followed on the snapshots to its end: a failure a moment after
  // "accepted" (an unknown or busy truck) is said in words like any refusal
  function followTasks(snap) {
    for (const t of snap.tasks || []) {
      const was = C.followed[t.task_id];
      if (was === undefined || was === t.status) continue;
      if (t.status === "failed") {
        delete C.followed[t.task_id];
        say("task", false, `task ${t.task_id} failed: ` + (t.error ? t.error.message : "no reason given"),
          { task_id: t.task_id, code: t.error ? t.error.code : null, status: t.status });
      } else if (t.status === "done") {
        delete C.followed[t.task_id];
        say("task", true, `task ${t.task_id} done` + (t.truck_id ? ` by ${t.truck_id}` : ""),
          { task_id: t.task_id, status: t.status });
      } else {
        C.followed[t.task_id] = t.status;
        say("task", null, `task ${t.task_id} ${t.status.replace("_", " ")}` +
          (t.truck_id ? ` · ${t.truck_id}` : "") + (t.eta_s !== null ? ` · ETA ${eta(t.eta_s)}` : ""),
          { task_id: t.task_id, status: t.status });
      }
    }
  }

  $("task-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const origin = $("task-origin").value, destination = $("task-destination").value;
    const truck = $("task-truck").value, raw = $("task-priority").value.trim();
    if (!origin || !destination) {
      say("new task", false, "this dashboard knows no named locations to choose from");
      return;
    }
    // a number field gives "" for what is not a number: sent as null, refused by the API in words
    const priority = $("task-priority").validity.badInput ? null : raw === "" ? 0 : Number(raw);
    const body = { origin: { location: origin }, destination: { location: destination }, priority };
    if (truck) body.truck_id = truck;
    const r = await busy($("task-submit"), () => call("POST", "/tasks", body));
    if (!r.ok) { refused("new task", r); return; }
    const st = r.data;
    follow(st.task_id, st.status);
    say("new task", true, `task ${st.task_id} ${st.status}: ${origin} → ${destination}, ` +
      (truck ? truck : "any truck"), { task_id: st.task_id, status: st.status });
  });

  $("tasks").addEventListener("click", async (e) => {
    const button = e.target.closest("button.cancel");
    if (!button) return;
    const id = button.dataset.task;
    const body = C.session && C.session.kind === "user" ? { reason: `from the dashboard, by ${C.session.name}` } : {};
    const r = await busy(button, () => call("POST", `/tasks/${encodeURIComponent(id)}/cancel`, body));
    if (!r.ok) { refused("cancel", r, `task ${id}`); return; }
    delete C.followed[id];  // its "failed" is this cancel, already said
    const st = r.data;
    say("cancel", true, `task ${id} cancelled, now ${st.status}` + (st.error ? `: ${st.error.message}` : ""),
      { task_id: id, status: st.status });
  });

  // -- closures on the map ---------------------------------------------------------------------
  const canvas = $("map"), modeButton = $("close-mode");
  const circleText = (c) => `circle at (${c.x.toFixed(0)}, ${c.y.toFixed(0)}) r ${c.r.toFixed(1)} m`;
  const cellM = () => {
    const t = D.snap && D.snap.terrain;
    return t ? (t.extent[1] - t.extent[0]) / t.cols : 1;
  };

  function setMode(on) {
    C.mode = on;
    C.drag = null;
    modeButton.setAttribute("aria-pressed", String(on));
    modeButton.classList.toggle("on", on);
    modeButton.textContent = on ? "drag on the map: centre to edge (Esc: stop)" : "close an area…";
    canvas.classList.toggle("drawing", on);
    D.redraw();
  }
  modeButton.addEventListener("click", () => {
    if (!C.mode && !(D.snap && D.snap.terrain)) {
      say("close", false, "there is no map to draw on: this dashboard has no site terrain");
    } else if (!C.mode && !D.geometry()) {
      say("close", false, "the map picture is not loaded yet: try again in a moment");
    } else {
      setMode(!C.mode);
    }
  });
  document.addEventListener("keydown", (e) => { if (e.key === "Escape" && C.mode) setMode(false); });

  function canvasXY(e) {
    const box = canvas.getBoundingClientRect();
    return [e.clientX - box.left, e.clientY - box.top];
  }
  canvas.addEventListener("pointerdown", (e) => {
    const g = D.geometry();
    if (!C.mode || e.button !== 0 || !g) return;
    const [X, Y] = canvasXY(e);
    C.drag = { X, Y, x: g.wx(X), y: g.wy(Y), r: 0 };
    canvas.setPointerCapture(e.pointerId);
    e.preventDefault();
    D.redraw();
  });
  const stretch = (e) => {
    const g = D.geometry();
    if (!C.drag || !g) return;
    const [X, Y] = canvasXY(e);
    C.drag.r = Math.hypot(X - C.drag.X, Y - C.drag.Y) * g.mPerPx;
  };
  canvas.addEventListener("pointermove", (e) => { if (C.drag) { stretch(e); D.redraw(); } });
  canvas.addEventListener("pointerup", (e) => {
    if (!C.drag) return;
    stretch(e);
    const d = C.drag;
    setMode(false);  // one closure per press of the button: no closure by a stray click
    closeArea(d);
  });
  canvas.addEventListener("pointercancel", () => { C.drag = null; D.redraw(); });

  function editWords(res) {
    const outs = res.outcomes || [];
    const applied = outs.filter((o) => o.outcome === "applied");
    const version = (outs.find((o) => o.version_after) || {}).version_after || null;
    const rerouted = [...new Set([].concat(...outs.map((o) => o.rerouted || [])))].sort(natural);
    const cells = Math.max(0, ...outs.map((o) => o.changed_cells || 0));
    let text;
    if (applied.length) {
      text = `terrain ${version}; re-routed: ${rerouted.length ? rerouted.join(", ") : "none"}; ` +
        `${cells} cell${cells === 1 ? "" : "s"} changed`;
    } else if (outs.some((o) => o.outcome === "repeat")) {
      text = "applied before (a repeat): nothing changed";
    } else {
      text = "it changes no cell: nothing changed";
    }
    if (outs.length < res.dispatchers_alive) {
      text += ` (${outs.length} of ${res.dispatchers_alive} dispatchers answered)`;
    }
    return { text, version, rerouted, applied: applied.length > 0 };
  }

  async function closeArea(d) {
    const cell = cellM();
    if (!(d.r >= cell)) {
      say("close", false, `drag farther from the centre: the circle's radius is ${d.r.toFixed(1)} m, ` +
        `a closure needs at least ${cell.toFixed(1)} m (one cell)`);
      return;
    }
    const circle = { x: round1(d.x), y: round1(d.y), r: round1(d.r) };
    const c = Object.assign({ n: ++closureSeq, state: "closing" }, circle);
    C.closures.push(c);
    renderClosures();
    const r = await call("POST", "/terrain/edits", { action: "close", circle });
    if (!r.ok) {
      C.closures = C.closures.filter((k) => k !== c);
      renderClosures();
      refused("close", r, circleText(circle));
      return;
    }
    const w = editWords(r.data);
    if (w.applied) {
      Object.assign(c, { state: "closed", update_id: r.data.update_id, version: w.version });
    } else {
      C.closures = C.closures.filter((k) => k !== c);  // nothing closed: nothing to reopen
    }
    renderClosures();
    say("close", true, `closed #${c.n}, ${circleText(circle)}: ${w.text}`,
      { n: c.n, update_id: r.data.update_id, version: w.version, rerouted: w.rerouted });
  }

  $("closures").addEventListener("click", async (e) => {
    const button = e.target.closest("button.reopen");
    if (!button) return;
    const c = C.closures.find((k) => String(k.n) === button.dataset.n);
    if (!c || c.state !== "closed") return;
    c.state = "reopening";
    renderClosures();
    const r = await call("POST", "/terrain/edits", { action: "open", circle: { x: c.x, y: c.y, r: c.r } });
    if (!r.ok) {
      c.state = "closed";
      renderClosures();
      refused("reopen", r, `#${c.n}, ${circleText(c)}`);
      return;
    }
    const w = editWords(r.data);
    C.closures = C.closures.filter((k) => k !== c);
    renderClosures();
    say("reopen", true, `reopened #${c.n}, ${circleText(c)}: ${w.text}`,
      { n: c.n, update_id: r.data.update_id, version: w.version, rerouted: w.rerouted });
  });

  function renderClosures() {
    const list = $("closures");
    list.innerHTML = C.closures.length ? C.closures.map((c) =>
      `<li class="closure st-${c.state}" data-n="${c.n}" title="${esc(c.update_id || "")}">#${c.n} ` +
      `(${c.x.toFixed(0)}, ${c.y.toFixed(0)}) r ${c.r.toFixed(0)} m ` +
      (c.state === "closed" ? `<button type="button" class="reopen" data-n="${c.n}">reopen</button>`
        : `<span class="muted">${c.state}…</span>`) + "</li>").join("")
      : `<li class="muted" id="no-closures">none made here</li>`;
    D.redraw();
  }

  // under the routes: the closures made here (red; grey while being closed or reopened) and the
  // circle being dragged
  function paintCircle(ctx, g, c, stroke, fill, label) {
    const X = g.px(c.x), Y = g.py(c.y), R = Math.max(2, c.r / g.mPerPx);
    ctx.beginPath();
    ctx.arc(X, Y, R, 0, 2 * Math.PI);
    ctx.fillStyle = fill;
    ctx.fill();
    ctx.setLineDash([5, 3]);
    ctx.lineWidth = 2;
    ctx.strokeStyle = stroke;
    ctx.stroke();
    ctx.setLineDash([]);
    if (label) {
      ctx.font = "bold 11px DejaVu Sans, sans-serif";
      ctx.fillStyle = stroke;
      ctx.fillText(label, X + R * 0.72 + 3, Y - R * 0.72 - 3);
    }
  }
  D.hooks.draw.push((ctx, g) => {
    for (const c of C.closures) {
      const live = c.state === "closed";
      paintCircle(ctx, g, c, live ? "#ff4d4d" : "#c8c8c8",
        live ? "rgba(255,60,60,0.22)" : "rgba(200,200,200,0.18)", "#" + c.n);
    }
    if (C.drag && C.drag.r > 0) {
      paintCircle(ctx, g, C.drag, "#ffe08a", "rgba(255,224,138,0.2)", C.drag.r.toFixed(0) + " m");
    }
  });
  D.hooks.state.push((snap) => { renderLocations(snap); renderTrucks(); followTasks(snap); });
  // the server refused the live view (no login yet, a logout elsewhere, an expired session)
  D.hooks.locked.push((locked) => {
    if (locked) { apiTrucks = []; renderTrucks(); renderLocations({ terrain: null }); }
    if (locked && C.session) whoami(); else renderSession();
  });

  renderSession();
  whoami();
})();
