// crashcast control-room dashboard: plain JS, no build step, no external resources.
//
// Data flow (all from this API, /api/v1):
//   cameras      GET /cameras + GET /cameras/{id}/status, polled every 2 s;
//   live frame   GET /cameras/{id}/stream.mjpg read with fetch() (so the API key goes in a header),
//                falling back to polling /frame.jpg;
//   road plane   WebSocket /ws/cameras/{id} (per-frame states), GET /vehicles until it is open;
//   danger map   GET /danger-map.png and /danger-map (JSON, drawn under the bird's-eye view);
//   alerts       GET /alerts once, then WebSocket /ws/alerts?last_id=..., resumed from the last
//                stream id seen; alerts and that id live in sessionStorage, so a reload or a
//                reconnect shows every alert exactly once.
"use strict";

(() => {
  const API = "/api/v1";
  const KEY = {
    token: "crashcast.token",
    lastId: "crashcast.alerts.last_id",
    alerts: "crashcast.alerts",
    acked: "crashcast.acked",
    camera: "crashcast.camera",
  };
  const MAX_ALERTS = 300; // kept in the tab (sessionStorage); older ones stay readable over REST
  const CRASH_TYPES = new Set(["crash_detected", "crash_predicted"]);
  const TYPE_RANK = { crash_detected: 5, crash_predicted: 4, conflict: 3, stopped_vehicle: 2, close_following: 1, speeding: 0 };
  const TYPE_LABEL = {
    crash_detected: "Crash detected",
    crash_predicted: "Crash predicted",
    conflict: "Conflict",
    stopped_vehicle: "Stopped vehicle",
    close_following: "Close following",
    speeding: "Speeding",
  };
  const WS_SILENCE_MS = 45000; // no message (not even a heartbeat) for this long: reconnect
  const CLOSE_GAP_M = 0.3; // footprints this close (or touching) are drawn red: adjacent lanes are ~1 m apart

  const $ = (id) => document.getElementById(id);

  // ------------------------------------------------------------------ storage (never fatal)
  const store = {
    get(k, fallback = null) {
      try {
        const v = sessionStorage.getItem(k);
        return v === null ? fallback : JSON.parse(v);
      } catch {
        return fallback;
      }
    },
    set(k, v) {
      try {
        sessionStorage.setItem(k, JSON.stringify(v));
      } catch {
        /* quota or privacy mode: the page still works, it just forgets on reload */
      }
    },
    del(k) {
      try {
        sessionStorage.removeItem(k);
      } catch {
        /* ignore */
      }
    },
  };

  // ------------------------------------------------------------------ small helpers
  function el(tag, attrs = {}, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs)) {
      if (v === undefined || v === null || v === false) continue;
      if (k === "class") e.className = v;
      else if (k === "text") e.textContent = v;
      else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
      else e.setAttribute(k, v === true ? "" : String(v));
    }
    for (const c of children) if (c !== null && c !== undefined) e.append(c);
    return e;
  }
  const num = (v, d = 1) => (typeof v === "number" && Number.isFinite(v) ? v.toFixed(d) : "–");
  // A track's first fixes give a guess, not a measurement, of its speed (speed_settled false): shown as such.
  const speedText = (v) => (v.speed_settled === false ? "…" : num(v.speed_kmh, 0));
  const pad2 = (n) => String(n).padStart(2, "0");
  function clockTime(ms) {
    const d = new Date(ms);
    return `${pad2(d.getHours())}:${pad2(d.getMinutes())}:${pad2(d.getSeconds())}`;
  }
  function ago(seconds) {
    if (!Number.isFinite(seconds)) return "never";
    if (seconds < 1.5) return "just now";
    if (seconds < 90) return `${Math.round(seconds)} s ago`;
    if (seconds < 5400) return `${Math.round(seconds / 60)} min ago`;
    return `${Math.round(seconds / 3600)} h ago`;
  }
  // Redis stream ids "ms-seq": compared numerically, never as strings.
  function parseSid(sid) {
    const m = /^(\d+)-(\d+)$/.exec(String(sid));
    return m ? [Number(m[1]), Number(m[2])] : null;
  }
  function sidAfter(a, b) {
    const pa = parseSid(a);
    const pb = parseSid(b);
    if (!pa) return false;
    if (!pb) return true;
    return pa[0] > pb[0] || (pa[0] === pb[0] && pa[1] > pb[1]);
  }
  const sidMs = (sid) => (parseSid(sid) || [Date.now()])[0];
  function backoff(attempt) {
    const base = Math.min(15000, 500 * 2 ** attempt);
    return base * (0.75 + Math.random() * 0.5); // jitter: 200 dashboards must not reconnect in lock-step
  }
  function wsUrl(path, params) {
    const q = new URLSearchParams();
    for (const [k, v] of Object.entries(params)) if (v !== null && v !== undefined && v !== "") q.set(k, v);
    if (state.token) q.set("token", state.token);
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const qs = q.toString();
    return `${proto}//${location.host}${API}${path}${qs ? "?" + qs : ""}`;
  }
  function locationText(loc) {
    if (!loc) return "";
    const parts = [];
    if (loc.road) parts.push(loc.road);
    if (loc.direction) parts.push(loc.direction);
    if (Number.isFinite(loc.lat) && Number.isFinite(loc.lon)) parts.push(`${loc.lat.toFixed(5)}, ${loc.lon.toFixed(5)}`);
    return parts.join(" · ");
  }

  // ------------------------------------------------------------------ state
  const state = {
    token: store.get(KEY.token, ""),
    needLogin: false,
    cameras: new Map(), // id -> {id, config, status}
    selected: store.get(KEY.camera, null),
    alerts: new Map(), // stream id -> {sid, alert, via}
    lastId: store.get(KEY.lastId, null),
    acked: store.get(KEY.acked, {}), // incident key -> rank of the type acknowledged
    live: null, // latest FrameState of the selected camera
    liveAt: 0,
    danger: null, // latest danger-map JSON of the selected camera
  };

  class AuthError extends Error {}

  async function api(path, opts = {}) {
    const headers = Object.assign({}, opts.headers || {});
    const token = state.token;
    if (token) headers.Authorization = `Bearer ${token}`;
    const r = await fetch(API + path, { cache: "no-store", ...opts, headers });
    if (r.status === 401) {
      // A refusal of a key the operator has since replaced says nothing about the new one.
      if (token !== state.token) throw new AuthError("stale key");
      let detail = "This API needs a key.";
      try {
        detail = (await r.json()).detail || detail;
      } catch {
        /* not JSON */
      }
      showLogin(state.token ? `The key was refused (${detail}).` : "This API needs a key.");
      throw new AuthError(detail);
    }
    return r;
  }
  async function apiJson(path) {
    const r = await api(path);
    if (!r.ok) {
      let detail = r.statusText;
      try {
        detail = (await r.json()).detail || detail;
      } catch {
        /* not JSON */
      }
      const err = new Error(detail);
      err.status = r.status;
      throw err;
    }
    return r.json();
  }

  // ------------------------------------------------------------------ login
  function takeHashParams() {
    if (!location.hash) return;
    const h = new URLSearchParams(location.hash.slice(1));
    let used = false;
    if (h.get("token")) {
      state.token = h.get("token");
      store.set(KEY.token, state.token);
      used = true;
    }
    if (h.get("camera")) {
      state.selected = h.get("camera");
      store.set(KEY.camera, state.selected);
      used = true;
    }
    // Take the key out of the address bar (and so out of history, screenshots and bookmarks).
    if (used) history.replaceState(null, "", location.pathname + location.search);
  }
  function showLogin(msg) {
    state.needLogin = true;
    $("login-msg").textContent = msg;
    const box = $("login");
    if (box.hidden) {
      box.hidden = false;
      $("login-key").focus();
    }
  }
  function hideLogin() {
    state.needLogin = false;
    $("login").hidden = true;
  }
  function onLogin(ev) {
    ev.preventDefault();
    const key = $("login-key").value.trim();
    if (!key) return;
    state.token = key;
    store.set(KEY.token, key);
    $("login-key").value = "";
    hideLogin();
    $("logout").hidden = false;
    restart();
  }
  function onLogout() {
    state.token = "";
    store.del(KEY.token);
    $("logout").hidden = true;
    alertFeed.stop();
    cameraFeed.stop();
    showLogin("Signed out.");
  }

  // ------------------------------------------------------------------ cameras
  async function refreshCameras() {
    try {
      const data = await apiJson("/cameras");
      const cams = Array.isArray(data) ? data : data.cameras || [];
      const seen = new Set();
      await Promise.all(
        cams.map(async (c) => {
          const id = c.id;
          seen.add(id);
          let status = null;
          try {
            status = await apiJson(`/cameras/${encodeURIComponent(id)}/status`);
          } catch (e) {
            if (e instanceof AuthError) throw e;
            status = { online: false, error: e.message };
          }
          state.cameras.set(id, { id, config: c.config || c, status });
        }),
      );
      for (const id of [...state.cameras.keys()]) if (!seen.has(id)) state.cameras.delete(id);
      if (state.needLogin) hideLogin();
      if ((!state.selected || !state.cameras.has(state.selected)) && state.cameras.size) {
        selectCamera([...state.cameras.keys()].sort()[0]);
      }
      renderCameras();
      renderCameraTitle();
    } catch (e) {
      if (!(e instanceof AuthError)) $("cams-count").textContent = `(API unreachable: ${e.message})`;
    }
  }
  function camName(id) {
    const c = state.cameras.get(id);
    return (c && c.config && c.config.name) || id;
  }
  function renderCameras() {
    const list = $("camera-list");
    const ids = [...state.cameras.keys()].sort((a, b) => camName(a).localeCompare(camName(b)));
    const rows = new Map([...list.children].map((li) => [li.dataset.camera, li]));
    let online = 0;
    for (const id of ids) {
      const c = state.cameras.get(id);
      const st = c.status || {};
      if (st.online) online += 1;
      let li = rows.get(id);
      if (!li) {
        li = el("li", { "data-camera": id });
        const btn = el("button", { type: "button", class: "cam", onclick: () => selectCamera(id) });
        btn.append(
          el("span", { class: "cam-name" }),
          el("span", { class: "cam-state" }),
          el("span", { class: "cam-stats" }),
          el("span", { class: "cam-where" }),
        );
        li.append(btn);
      }
      rows.delete(id);
      list.append(li); // keeps the order sorted (moves an existing node)
      const btn = li.firstChild;
      btn.setAttribute("aria-pressed", String(id === state.selected));
      li.dataset.online = String(Boolean(st.online));
      btn.querySelector(".cam-name").textContent = camName(id);
      const stEl = btn.querySelector(".cam-state");
      stEl.textContent = st.online ? "online" : "offline";
      stEl.className = `cam-state ${st.online ? "on" : "off"}`;
      const age = st.last_frame_at ? Date.now() / 1000 - st.last_frame_at : NaN;
      btn.querySelector(".cam-stats").textContent =
        `${num(st.fps, 1)} fps · ${st.dropped_frames ?? 0} dropped` +
        (st.frame_age_ms != null ? ` · lag ${Math.round(st.frame_age_ms)} ms` : "") +
        ` · last frame ${ago(age)}` +
        (!st.online && st.error ? ` · ${st.error}` : "");
      btn.querySelector(".cam-where").textContent = locationText(c.config.location);
    }
    for (const li of rows.values()) li.remove();
    $("cams-count").textContent = ids.length ? `(${online}/${ids.length} online)` : "";
    $("cams-empty").hidden = ids.length > 0;
  }
  function renderCameraTitle() {
    const id = state.selected;
    const c = id && state.cameras.get(id);
    $("cam-title").textContent = id ? `${camName(id)} (${id})` : "no camera selected";
    $("cam-where").textContent = c ? locationText(c.config.location) : "";
  }
  function selectCamera(id) {
    if (id === state.selected && cameraFeed.running) return;
    state.selected = id;
    store.set(KEY.camera, id);
    state.live = null;
    state.danger = null;
    renderVehicles();
    renderCameras();
    renderCameraTitle();
    renderAlerts();
    cameraFeed.start(id);
  }

  // ------------------------------------------------------------------ live camera: frames, states, danger map
  const cameraFeed = {
    running: false,
    gen: 0,
    abort: null,
    ws: null,
    timers: [],
    start(id) {
      this.stop();
      if (!id) return;
      this.running = true;
      const gen = ++this.gen;
      this.abort = new AbortController();
      setPill("conn-camera", "connecting", "camera: connecting");
      this.frames(id, gen);
      this.states(id, gen, 0);
      this.pollVehicles(id, gen);
      this.pollDanger(id, gen);
    },
    stop() {
      this.running = false;
      this.gen += 1;
      if (this.abort) this.abort.abort();
      if (this.ws) this.ws.close(1000, "camera changed");
      this.ws = null;
      for (const t of this.timers) clearTimeout(t);
      this.timers = [];
    },
    later(fn, ms) {
      this.timers.push(setTimeout(fn, ms));
    },
    alive(gen) {
      return this.running && gen === this.gen;
    },

    // MJPEG through fetch (a plain <img src> could not send the key); polling frame.jpg if that fails.
    async frames(id, gen) {
      const path = `/cameras/${encodeURIComponent(id)}/stream.mjpg?fps=10`;
      try {
        const r = await api(path, { signal: this.abort.signal });
        if (!r.ok || !r.body) throw new Error(`stream: HTTP ${r.status}`);
        await readMjpeg(r.body.getReader(), (jpeg) => this.alive(gen) && showFrame(jpeg, "mjpeg"));
        if (this.alive(gen)) this.later(() => this.frames(id, gen), 1000); // stream ended: reopen
      } catch (e) {
        if (!this.alive(gen) || e instanceof AuthError) return;
        this.pollFrame(id, gen);
      }
    },
    async pollFrame(id, gen) {
      if (!this.alive(gen)) return;
      try {
        const r = await api(`/cameras/${encodeURIComponent(id)}/frame.jpg`, { signal: this.abort.signal });
        if (r.ok) showFrame(await r.blob(), "poll");
        else if (r.status === 404) $("frame-msg").textContent = "No frame yet (no worker is publishing this camera)";
      } catch (e) {
        if (e instanceof AuthError) return;
      }
      this.later(() => this.pollFrame(id, gen), 500);
    },

    // Per-frame states over the camera's WebSocket (only new frames: the past is not needed here).
    states(id, gen, attempt) {
      if (!this.alive(gen) || state.needLogin) {
        if (this.alive(gen)) this.later(() => this.states(id, gen, attempt), 1000);
        return;
      }
      const ws = new WebSocket(wsUrl(`/ws/cameras/${encodeURIComponent(id)}`, {}));
      this.ws = ws;
      let hello = false;
      let silence = null;
      const watchdog = () => {
        clearTimeout(silence);
        silence = setTimeout(() => ws.close(4000, "silent"), WS_SILENCE_MS);
      };
      ws.onmessage = (ev) => {
        watchdog();
        const msg = parseJson(ev.data);
        if (!msg) return;
        if (msg.type === "hello") {
          hello = true;
          attempt = 0;
          setPill("conn-camera", "open", `camera: live`);
        }
        const st = msg.type === "state" ? msg.state : msg.vehicles && msg.frame !== undefined ? msg : null;
        if (st) setLive(st);
      };
      ws.onclose = () => {
        clearTimeout(silence);
        if (!this.alive(gen) || this.ws !== ws) return;
        this.ws = null;
        const wait = backoff(hello ? 0 : attempt);
        setPill("conn-camera", "down", `camera: reconnecting in ${Math.round(wait / 1000)} s`);
        this.later(() => this.states(id, gen, attempt + 1), wait);
      };
      watchdog();
    },
    // Until the WebSocket is open (and whenever it is down), the latest state over REST.
    async pollVehicles(id, gen) {
      if (!this.alive(gen)) return;
      const wsOpen = this.ws && this.ws.readyState === WebSocket.OPEN;
      if (!wsOpen || Date.now() - state.liveAt > 5000) {
        try {
          setLive(await apiJson(`/cameras/${encodeURIComponent(id)}/vehicles`));
        } catch (e) {
          if (e.status === 404 && !state.live) $("veh-meta").textContent = "— no live state yet";
        }
      }
      this.later(() => this.pollVehicles(id, gen), 1000);
    },
    async pollDanger(id, gen) {
      if (!this.alive(gen)) return;
      const base = `/cameras/${encodeURIComponent(id)}`;
      try {
        const r = await api(`${base}/danger-map.png`, { signal: this.abort.signal });
        if (r.ok) {
          setBlobImage($("danger"), await r.blob());
          $("danger-msg").textContent = `Danger map at ${clockTime(Date.now())} (probability that two vehicles meet)`;
          state.danger = await apiJson(`${base}/danger-map`);
          scheduleDraw();
        } else if (r.status === 404) {
          $("danger-msg").textContent = "Danger map: none yet";
        }
      } catch {
        /* next poll */
      }
      this.later(() => this.pollDanger(id, gen), 3000);
    },
  };

  function parseJson(text) {
    try {
      return JSON.parse(text);
    } catch {
      return null;
    }
  }
  function setPill(id, s, text) {
    const p = $(id);
    p.dataset.state = s;
    p.textContent = text;
  }

  // multipart/x-mixed-replace: "--boundary\r\nContent-Type: image/jpeg\r\nContent-Length: N\r\n\r\n<N bytes>\r\n"
  async function readMjpeg(reader, onJpeg) {
    let buf = new Uint8Array(0);
    const dec = new TextDecoder();
    for (;;) {
      const { value, done } = await reader.read();
      if (done) return;
      const next = new Uint8Array(buf.length + value.length);
      next.set(buf);
      next.set(value, buf.length);
      buf = next;
      for (;;) {
        const he = headerEnd(buf);
        if (he < 0) {
          if (buf.length > 4096) throw new Error("MJPEG: no part header found");
          break;
        }
        const m = /content-length:\s*(\d+)/i.exec(dec.decode(buf.subarray(0, he)));
        if (!m) throw new Error("MJPEG part without Content-Length");
        const len = Number(m[1]);
        const start = he + 4;
        if (buf.length < start + len) break;
        onJpeg(new Blob([buf.slice(start, start + len)], { type: "image/jpeg" }));
        buf = buf.slice(start + len);
      }
    }
  }
  function headerEnd(buf) {
    const n = Math.min(buf.length, 4096); // part headers are short; bodies are skipped by length
    for (let i = 0; i + 3 < n; i++) {
      if (buf[i] === 13 && buf[i + 1] === 10 && buf[i + 2] === 13 && buf[i + 3] === 10) return i;
    }
    return -1;
  }
  function setBlobImage(img, blob) {
    const old = img.dataset.blob;
    const url = URL.createObjectURL(blob);
    img.dataset.blob = url;
    img.src = url;
    if (old) setTimeout(() => URL.revokeObjectURL(old), 1000);
  }
  let lastFrameAt = 0;
  function showFrame(blob, source) {
    lastFrameAt = Date.now();
    $("frame").dataset.source = source;
    setBlobImage($("frame"), blob);
    $("frame-msg").textContent = `Annotated frame, received ${clockTime(lastFrameAt)}`;
  }

  // ------------------------------------------------------------------ vehicles, gaps, bird's-eye view
  function setLive(st) {
    if (!st || !Array.isArray(st.vehicles)) return;
    if (st.camera && state.selected && st.camera !== state.selected) return;
    if (state.live && st.frame !== undefined && state.live.frame === st.frame && state.live.t === st.t) {
      state.liveAt = Date.now();
      return;
    }
    state.live = st;
    state.liveAt = Date.now();
    renderVehicles();
    scheduleDraw();
  }
  const cls = (v) => v.class ?? v.cls ?? "vehicle";

  // Distance between two convex quads (0 when they touch or overlap) and the closest points.
  function cross(o, a, b) {
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
  }
  function inside(p, poly) {
    let sign = 0;
    for (let i = 0; i < poly.length; i++) {
      const c = cross(poly[i], poly[(i + 1) % poly.length], p);
      if (c !== 0) {
        if (sign === 0) sign = Math.sign(c);
        else if (Math.sign(c) !== sign) return false;
      }
    }
    return true;
  }
  function segsCross(a, b, c, d) {
    const d1 = cross(c, d, a);
    const d2 = cross(c, d, b);
    const d3 = cross(a, b, c);
    const d4 = cross(a, b, d);
    return d1 * d2 < 0 && d3 * d4 < 0;
  }
  function closestOnSeg(p, a, b) {
    const dx = b[0] - a[0];
    const dy = b[1] - a[1];
    const l2 = dx * dx + dy * dy;
    const t = l2 > 0 ? Math.max(0, Math.min(1, ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2)) : 0;
    return [a[0] + t * dx, a[1] + t * dy];
  }
  function quadGap(A, B) {
    for (const p of A) if (inside(p, B)) return { d: 0, p, q: p };
    for (const p of B) if (inside(p, A)) return { d: 0, p, q: p };
    for (let i = 0; i < 4; i++)
      for (let j = 0; j < 4; j++) if (segsCross(A[i], A[(i + 1) % 4], B[j], B[(j + 1) % 4])) return { d: 0, p: A[i], q: A[i] };
    let best = { d: Infinity, p: null, q: null };
    const visit = (P, Q, swap) => {
      for (const p of P)
        for (let j = 0; j < 4; j++) {
          const q = closestOnSeg(p, Q[j], Q[(j + 1) % 4]);
          const d = Math.hypot(p[0] - q[0], p[1] - q[1]);
          if (d < best.d) best = swap ? { d, p: q, q: p } : { d, p, q };
        }
    };
    visit(A, B, false);
    visit(B, A, true);
    return best;
  }
  function nearestGaps(vehicles) {
    const out = new Map(); // id -> {other, d, p, q}
    const ok = vehicles.filter((v) => Array.isArray(v.footprint_m) && v.footprint_m.length === 4);
    for (let i = 0; i < ok.length; i++)
      for (let j = i + 1; j < ok.length; j++) {
        const g = quadGap(ok[i].footprint_m, ok[j].footprint_m);
        for (const [a, b, p, q] of [
          [ok[i], ok[j], g.p, g.q],
          [ok[j], ok[i], g.q, g.p],
        ]) {
          const cur = out.get(a.id);
          if (!cur || g.d < cur.d) out.set(a.id, { other: b.id, d: g.d, p, q });
        }
      }
    return out;
  }

  function renderVehicles() {
    const body = $("vehicle-rows");
    const st = state.live;
    const vs = st ? st.vehicles : [];
    const gaps = nearestGaps(vs);
    const rows = [];
    for (const v of [...vs].sort((a, b) => a.id - b.id)) {
      const g = gaps.get(v.id);
      rows.push(
        el(
          "tr",
          { "data-vehicle": v.id, class: g && g.d < CLOSE_GAP_M ? "close" : null },
          el("td", { text: String(v.id) }),
          el("td", { text: cls(v) }),
          el("td", {
            class: "n",
            text: speedText(v),
            title: v.speed_settled === false ? "settling: the track's first fixes" : null,
          }),
          el("td", { class: "n", text: num(v.x_m, 1) }),
          el("td", { class: "n", text: num(v.y_m, 1) }),
          el("td", { class: "n", text: g ? `${num(g.d, 1)} m to ${g.other}` : "–" }),
        ),
      );
    }
    body.replaceChildren(...rows);
    $("veh-meta").textContent = st ? `— frame ${st.frame}, ${vs.length} vehicle${vs.length === 1 ? "" : "s"}` : "";
  }

  let drawPending = false;
  function scheduleDraw() {
    if (drawPending) return;
    drawPending = true;
    requestAnimationFrame(() => {
      drawPending = false;
      drawBev();
    });
  }
  const view = { x0: 0, x1: 40, y0: -10, y1: 10 }; // eased towards the content, so it does not jump
  const CLASS_COLOUR = { car: "#4ea1ff", truck: "#ffb547", bus: "#c792ea", motorcycle: "#7fdbca", bicycle: "#addb67" };

  function drawBev() {
    const cv = $("bev");
    const dpr = window.devicePixelRatio || 1;
    const W = cv.clientWidth || cv.width;
    const H = cv.clientHeight || cv.height;
    if (cv.width !== Math.round(W * dpr) || cv.height !== Math.round(H * dpr)) {
      cv.width = Math.round(W * dpr);
      cv.height = Math.round(H * dpr);
    }
    const ctx = cv.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.fillStyle = "#0d1117";
    ctx.fillRect(0, 0, W, H);
    const vs = state.live ? state.live.vehicles.filter((v) => Array.isArray(v.footprint_m)) : [];

    // Fit what is there (footprints and predictions) with a margin; keep metres square.
    const xs = [];
    const ys = [];
    for (const v of vs) {
      for (const p of v.footprint_m) {
        xs.push(p[0]);
        ys.push(p[1]);
      }
      for (const p of Object.values(v.pred || {})) {
        xs.push(p[0]);
        ys.push(p[1]);
      }
    }
    const finite = (a) => a.filter(Number.isFinite);
    const fx = finite(xs);
    const fy = finite(ys);
    if (fx.length && fy.length) {
      const t = { x0: Math.min(...fx) - 5, x1: Math.max(...fx) + 5, y0: Math.min(...fy) - 3, y1: Math.max(...fy) + 3 };
      const k = view.fitted ? 0.25 : 1;
      for (const key of ["x0", "x1", "y0", "y1"]) view[key] += (t[key] - view[key]) * k;
      view.fitted = true;
    }
    const pad = 28;
    const sx = (W - 2 * pad) / Math.max(20, view.x1 - view.x0);
    const sy = (H - 2 * pad) / Math.max(10, view.y1 - view.y0);
    const s = Math.min(sx, sy);
    const cx = (view.x0 + view.x1) / 2;
    const cy = (view.y0 + view.y1) / 2;
    const X = (x) => W / 2 + (x - cx) * s;
    const Y = (y) => H / 2 - (y - cy) * s; // +y up, as on the danger map

    // Danger map underneath: cell (ix, iy) has lower-left corner origin + (ix, iy) * cell.
    const dm = state.danger;
    if (dm && Array.isArray(dm.danger) && Array.isArray(dm.origin_m) && dm.cell_m > 0) {
      const c = dm.cell_m;
      for (let iy = 0; iy < dm.danger.length; iy++) {
        const row = dm.danger[iy];
        for (let ix = 0; ix < row.length; ix++) {
          const v = row[ix];
          if (!(v > 0.02)) continue;
          ctx.fillStyle = `rgba(255, 70, 40, ${Math.min(0.85, v)})`;
          const x = X(dm.origin_m[0] + ix * c);
          const y = Y(dm.origin_m[1] + (iy + 1) * c);
          ctx.fillRect(x, y, c * s + 0.5, c * s + 0.5);
        }
      }
    }

    // Metre grid with labels.
    const step = [1, 2, 5, 10, 20, 50, 100].find((d) => d * s >= 45) || 200;
    ctx.strokeStyle = "#222b36";
    ctx.fillStyle = "#7d8590";
    ctx.lineWidth = 1;
    ctx.font = "11px system-ui, sans-serif";
    const xa = cx - W / 2 / s;
    const xb = cx + W / 2 / s;
    const ya = cy - H / 2 / s;
    const yb = cy + H / 2 / s;
    for (let x = Math.ceil(xa / step) * step; x <= xb; x += step) {
      ctx.beginPath();
      ctx.moveTo(X(x), 0);
      ctx.lineTo(X(x), H);
      ctx.stroke();
      ctx.fillText(`${x} m`, X(x) + 3, H - 4);
    }
    for (let y = Math.ceil(ya / step) * step; y <= yb; y += step) {
      ctx.beginPath();
      ctx.moveTo(0, Y(y));
      ctx.lineTo(W, Y(y));
      ctx.stroke();
      ctx.fillText(`${y} m`, 3, Y(y) - 3);
    }

    const gaps = nearestGaps(vs);
    // Gaps between neighbours: each nearest pair once, closest points joined.
    const drawn = new Set();
    const gapLabels = []; // drawn after the vehicles, so footprints never hide them
    ctx.font = "bold 12px system-ui, sans-serif";
    for (const [id, g] of gaps) {
      const key = [id, g.other].sort().join("-");
      if (drawn.has(key) || !g.p || !Number.isFinite(g.d)) continue;
      drawn.add(key);
      const close = g.d < CLOSE_GAP_M;
      ctx.strokeStyle = close ? "#ff5c5c" : "#8b949e";
      ctx.setLineDash([4, 3]);
      ctx.beginPath();
      ctx.moveTo(X(g.p[0]), Y(g.p[1]));
      ctx.lineTo(X(g.q[0]), Y(g.q[1]));
      ctx.stroke();
      ctx.setLineDash([]);
      gapLabels.push({ text: `${g.d.toFixed(1)} m`, x: X((g.p[0] + g.q[0]) / 2) + 4, y: Y((g.p[1] + g.q[1]) / 2) - 4, close });
    }

    const labels = []; // drawn label boxes, so that labels of neighbours do not overprint each other
    for (const v of vs) {
      const colour = CLASS_COLOUR[cls(v)] || "#9da7b3";
      // Predictions: a dashed path through the predicted centres, a ring at each horizon.
      const preds = Object.entries(v.pred || {})
        .map(([h, p]) => [Number(h), p])
        .filter(([h, p]) => Number.isFinite(h) && Array.isArray(p))
        .sort((a, b) => a[0] - b[0]);
      if (preds.length) {
        ctx.strokeStyle = colour;
        ctx.globalAlpha = 0.7;
        ctx.setLineDash([2, 4]);
        ctx.beginPath();
        ctx.moveTo(X(v.x_m), Y(v.y_m));
        for (const [, p] of preds) ctx.lineTo(X(p[0]), Y(p[1]));
        ctx.stroke();
        ctx.setLineDash([]);
        for (const [, p] of preds) {
          ctx.beginPath();
          ctx.arc(X(p[0]), Y(p[1]), 4, 0, 2 * Math.PI);
          ctx.stroke();
        }
        ctx.globalAlpha = 1;
      }
      ctx.beginPath();
      v.footprint_m.forEach((p, i) => (i ? ctx.lineTo(X(p[0]), Y(p[1])) : ctx.moveTo(X(p[0]), Y(p[1]))));
      ctx.closePath();
      ctx.fillStyle = colour + "cc";
      ctx.fill();
      ctx.strokeStyle = "#ffffff";
      ctx.lineWidth = 1.5;
      ctx.stroke();
      ctx.lineWidth = 1;
      const top = Y(Math.max(...v.footprint_m.map((p) => p[1])));
      ctx.font = "bold 12px system-ui, sans-serif";
      const text = `#${v.id} ${speedText(v)} km/h`;
      const w = ctx.measureText(text).width;
      const box = { x: X(v.x_m) - w / 2, y: top - 18, w, h: 14 };
      for (let k = 0; k < 4 && labels.some((o) => box.x < o.x + o.w && o.x < box.x + box.w && box.y < o.y + o.h && o.y < box.y + box.h); k++) {
        box.y -= 14;
      }
      labels.push(box);
      ctx.fillStyle = "rgba(13, 17, 23, 0.75)";
      ctx.fillRect(box.x - 2, box.y, box.w + 4, box.h + 2);
      ctx.fillStyle = "#ffffff";
      ctx.fillText(text, box.x, box.y + 12);
    }
    const hits = (b) => labels.some((o) => b.x < o.x + o.w && o.x < b.x + b.w && b.y < o.y + o.h && o.y < b.y + b.h);
    ctx.font = "bold 11px system-ui, sans-serif";
    for (const gl of gapLabels) {
      const box = { x: gl.x, y: gl.y - 11, w: ctx.measureText(gl.text).width, h: 12 };
      for (let k = 0; k < 4 && hits(box); k++) box.y += 12;
      labels.push(box);
      ctx.fillStyle = "rgba(13, 17, 23, 0.75)";
      ctx.fillRect(box.x - 2, box.y, box.w + 4, box.h + 2);
      ctx.fillStyle = gl.close ? "#ff5c5c" : "#c9d1d9";
      ctx.fillText(gl.text, box.x, box.y + 10);
    }
    if (!vs.length) {
      ctx.fillStyle = "#7d8590";
      ctx.font = "14px system-ui, sans-serif";
      ctx.fillText(state.live ? "No vehicles on the road" : "Waiting for live state…", 16, 24);
    }
    let label = `Bird's-eye view: ${vs.length} vehicle${vs.length === 1 ? "" : "s"}`;
    const closest = [...gaps.values()].sort((a, b) => a.d - b.d)[0];
    if (closest && Number.isFinite(closest.d)) label += `, closest gap ${closest.d.toFixed(1)} m`;
    cv.setAttribute("aria-label", label);
    cv.dataset.vehicles = String(vs.length);
  }

  // ------------------------------------------------------------------ alerts
  const incidentKey = (a) => `${a.camera || "?"}/${a.id}`;
  function rank(type) {
    return TYPE_RANK[type] ?? 0;
  }

  function addAlert(sid, alert, via) {
    if (!sid || !alert || state.alerts.has(sid)) return false; // the same stream entry never twice
    state.alerts.set(sid, { sid, alert, via });
    if (!state.lastId || sidAfter(sid, state.lastId)) state.lastId = sid;
    return true;
  }
  function persistAlerts() {
    let list = [...state.alerts.values()].sort((a, b) => (sidAfter(a.sid, b.sid) ? 1 : -1));
    if (list.length > MAX_ALERTS) {
      for (const e of list.slice(0, list.length - MAX_ALERTS)) state.alerts.delete(e.sid);
      list = list.slice(-MAX_ALERTS);
    }
    store.set(KEY.alerts, list.map((e) => ({ sid: e.sid, alert: e.alert, via: e.via })));
    const live = new Set(list.map((e) => incidentKey(e.alert)));
    for (const k of Object.keys(state.acked)) if (!live.has(k)) delete state.acked[k];
    store.set(KEY.acked, state.acked);
    store.set(KEY.lastId, state.lastId);
  }
  // One row per incident: the latest update, with how many there were.
  function incidents() {
    const byKey = new Map();
    const entries = [...state.alerts.values()].sort((a, b) => (sidAfter(a.sid, b.sid) ? 1 : -1));
    for (const e of entries) {
      const k = incidentKey(e.alert);
      const cur = byKey.get(k);
      byKey.set(k, {
        key: k,
        latest: e,
        first: cur ? cur.first : e,
        count: (cur ? cur.count : 0) + 1,
        maxRank: Math.max(cur ? cur.maxRank : -1, rank(e.alert.type)),
        maxType: cur && cur.maxRank >= rank(e.alert.type) ? cur.maxType : e.alert.type,
      });
    }
    return [...byKey.values()].sort((a, b) => (sidAfter(a.latest.sid, b.latest.sid) ? -1 : 1));
  }
  // Acknowledged until the incident escalates to a more serious type.
  const isAcked = (inc) => inc.key in state.acked && state.acked[inc.key] >= inc.maxRank;
  function acknowledge(inc) {
    state.acked[inc.key] = inc.maxRank;
    store.set(KEY.acked, state.acked);
    renderAlerts();
    const btn = document.querySelector(`#alert-list li[data-incident="${CSS.escape(inc.key)}"] button.ack`);
    if (btn) btn.focus();
  }

  function alertLocation(a) {
    const loc = a.camera_location || {};
    const where = el("span", { class: "where" });
    const bits = [];
    if (loc.road) bits.push(loc.road);
    if (loc.direction) bits.push(loc.direction);
    if (bits.length) where.append(el("span", { class: "road", text: bits.join(", ") }));
    if (Number.isFinite(loc.lat) && Number.isFinite(loc.lon)) {
      const ll = `${loc.lat.toFixed(5)}, ${loc.lon.toFixed(5)}`;
      where.append(" ", el("a", { class: "latlon", href: `geo:${loc.lat},${loc.lon}`, text: ll, title: "open in a map app" }));
    }
    if (!bits.length && !(Number.isFinite(loc.lat) && Number.isFinite(loc.lon))) where.textContent = "location not configured";
    return where;
  }
  function measuresText(a) {
    const m = a.measures || {};
    const parts = Object.entries(m)
      .filter(([, v]) => v !== null && v !== undefined)
      .map(([k, v]) => `${k.replace(/_/g, " ")} ${typeof v === "number" ? v.toFixed(2) : v}`);
    const lm = Array.isArray(a.location_m) ? ` · at (${num(a.location_m[0], 1)}, ${num(a.location_m[1], 1)}) m` : "";
    return parts.join(" · ") + lm;
  }

  function alertRow(inc) {
    const a = inc.latest.alert;
    const acked = isAcked(inc);
    const crash = CRASH_TYPES.has(a.type) || CRASH_TYPES.has(inc.maxType);
    const li = el("li", {
      class: `alert t-${a.type}${crash ? " crash" : ""}${acked ? " acked" : " new"}`,
      "data-incident": inc.key,
      "data-alert-id": a.id,
      "data-stream-id": inc.latest.sid,
      "data-type": a.type,
      "data-camera": a.camera || "",
      "data-via": inc.latest.via,
    });
    const sev = Math.round((a.severity ?? 0) * 100);
    li.append(
      el(
        "div",
        { class: "a-head" },
        el("span", { class: "a-type", text: TYPE_LABEL[a.type] || a.type }),
        el("span", { class: "a-sev", title: "severity", text: `${sev}%` }),
        el("time", { class: "a-time", datetime: new Date(sidMs(inc.latest.sid)).toISOString(), text: clockTime(sidMs(inc.latest.sid)) }),
      ),
      el("div", { class: "a-cam" }, el("strong", { class: "cam-name", text: a.camera_name || a.camera || "unknown camera" }), " ", alertLocation(a)),
      el(
        "div",
        { class: "a-detail" },
        `vehicles ${(a.vehicles || []).join(", ") || "–"}`,
        inc.count > 1 ? ` · ${inc.count} updates` : "",
        ` · ${measuresText(a)}`,
      ),
      el("button", {
        type: "button",
        class: "ack",
        "aria-pressed": String(acked),
        disabled: acked,
        text: acked ? "Acknowledged" : "Acknowledge",
        onclick: () => acknowledge(inc),
      }),
    );
    return li;
  }

  function renderAlerts() {
    const all = incidents();
    const onlySel = $("only-selected").checked;
    const hideAcked = $("hide-acked").checked;
    const shown = all.filter((inc) => (!onlySel || inc.latest.alert.camera === state.selected) && (!hideAcked || !isAcked(inc)));
    $("alert-list").replaceChildren(...shown.map(alertRow));
    $("alerts-empty").hidden = shown.length > 0;
    $("alerts-count").textContent = all.length ? `(${shown.length} of ${all.length})` : "";
    renderBanner(all);
  }

  function renderBanner(all) {
    const hot = all.filter((inc) => CRASH_TYPES.has(inc.maxType) && !isAcked(inc));
    const banner = $("banner");
    // Re-render only on a change: the banner is an assertive live region, every render is read out.
    const sig = hot.map((inc) => inc.latest.sid).join(",");
    if (banner.dataset.sig === sig) return;
    banner.dataset.sig = sig;
    banner.hidden = hot.length === 0;
    document.body.classList.toggle("alarm", hot.length > 0);
    document.title = hot.length ? `(${hot.length}) CRASH · crashcast` : "crashcast · control room";
    $("banner-list").replaceChildren(
      ...hot.map((inc) => {
        const a = inc.latest.alert;
        return el(
          "li",
          { "data-incident": inc.key, "data-alert-id": a.id },
          el("strong", { class: "b-type", text: (TYPE_LABEL[inc.maxType] || inc.maxType).toUpperCase() }),
          el("span", { class: "b-cam", text: a.camera_name || a.camera || "unknown camera" }),
          alertLocation(a),
          el("time", { text: clockTime(sidMs(inc.latest.sid)) }),
          el("button", {
            type: "button",
            class: "ack",
            text: "Acknowledge",
            "aria-label": `Acknowledge ${TYPE_LABEL[inc.maxType] || inc.maxType} at ${a.camera_name || a.camera}`,
            onclick: () => acknowledge(inc),
          }),
        );
      }),
    );
  }

  const alertFeed = {
    ws: null,
    gen: 0,
    timer: null,
    running: false,
    async start() {
      this.stop();
      this.running = true;
      const gen = ++this.gen;
      // First visit in this tab: recent history over REST, then the WebSocket resumes after it.
      if (!state.lastId) {
        try {
          const page = await apiJson("/alerts?limit=50");
          const items = Array.isArray(page) ? page : page.alerts || [];
          for (const it of items) addAlert(it.stream_id, it.alert || it, "rest");
          // Nothing yet: resume from the start, so an alert between this GET and the connect is not lost.
          if (!state.lastId) state.lastId = "0";
          persistAlerts();
          renderAlerts();
        } catch (e) {
          if (e instanceof AuthError) {
            this.running = false;
            return;
          }
        }
      }
      if (gen === this.gen) this.connect(gen, 0);
    },
    stop() {
      this.running = false;
      this.gen += 1;
      clearTimeout(this.timer);
      if (this.ws) this.ws.close(1000, "stopped");
      this.ws = null;
    },
    connect(gen, attempt) {
      if (gen !== this.gen) return;
      if (state.needLogin) {
        this.timer = setTimeout(() => this.connect(gen, attempt), 1000);
        return;
      }
      setPill("conn-alerts", "connecting", "alerts: connecting");
      const ws = new WebSocket(wsUrl("/ws/alerts", { last_id: state.lastId }));
      this.ws = ws;
      let hello = false;
      let silence = null;
      const watchdog = () => {
        clearTimeout(silence);
        silence = setTimeout(() => ws.close(4000, "silent"), WS_SILENCE_MS);
      };
      ws.onmessage = (ev) => {
        watchdog();
        const msg = parseJson(ev.data);
        if (!msg) return;
        if (msg.type === "hello") {
          hello = true;
          attempt = 0;
          if (!state.lastId && msg.last_id) state.lastId = msg.last_id;
          setPill("conn-alerts", "open", "alerts: live");
          return;
        }
        if (msg.type === "heartbeat") {
          setPill("conn-alerts", "open", `alerts: live (${clockTime(Date.now())})`);
          return;
        }
        // {"type":"alert","stream_id":..,"alert":{..}}; a bare alert with a stream_id is accepted too.
        const alert = msg.alert || (msg.id && msg.type in TYPE_LABEL ? msg : null);
        if (alert && addAlert(msg.stream_id, alert, "ws")) {
          persistAlerts();
          renderAlerts();
          if (!CRASH_TYPES.has(alert.type)) {
            // Crashes are announced by the banner (role=alert); the rest politely, once.
            $("announce").textContent = `${TYPE_LABEL[alert.type] || alert.type} at ${alert.camera_name || alert.camera}`;
          }
        }
      };
      ws.onclose = (ev) => {
        clearTimeout(silence);
        if (gen !== this.gen || this.ws !== ws) return;
        this.ws = null;
        if (!hello) refreshCameras(); // a refused handshake says nothing in a browser: a REST call shows why
        const next = hello ? 0 : attempt + 1;
        const wait = backoff(hello ? 0 : attempt);
        setPill("conn-alerts", "down", `alerts: offline, reconnecting in ${Math.round(wait / 1000)} s (code ${ev.code})`);
        this.timer = setTimeout(() => this.connect(gen, next), wait);
      };
      watchdog();
    },
  };

  // ------------------------------------------------------------------ boot
  function restart() {
    refreshCameras().then(() => {
      if (state.selected && !cameraFeed.running) cameraFeed.start(state.selected);
    });
    alertFeed.start();
  }
  function tick() {
    $("clock").textContent = clockTime(Date.now());
    if (lastFrameAt && Date.now() - lastFrameAt > 5000) {
      $("frame-msg").textContent = `No new frame since ${clockTime(lastFrameAt)} (${ago((Date.now() - lastFrameAt) / 1000)})`;
    }
  }

  function boot() {
    takeHashParams();
    for (const e of store.get(KEY.alerts, [])) addAlert(e.sid, e.alert, "stored");
    $("login-form").addEventListener("submit", onLogin);
    $("logout").addEventListener("click", onLogout);
    $("logout").hidden = !state.token;
    $("only-selected").addEventListener("change", renderAlerts);
    $("hide-acked").addEventListener("change", renderAlerts);
    window.addEventListener("resize", scheduleDraw);
    renderAlerts();
    renderVehicles();
    drawBev();
    restart();
    setInterval(refreshCameras, 2000);
    setInterval(tick, 1000);
    tick();
  }

  // Exposed for the browser test and for operators poking in the console; nothing depends on it.
  window.crashcast = { state, incidents };
  boot();
})();
