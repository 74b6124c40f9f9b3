// vloc viewer: plain JavaScript, no library, no network beyond this server.
// The map is an SVG redrawn in screen coordinates from a world->screen transform
// (screen = (tx + s*x, ty - s*y): y up in the world, down on screen).
'use strict';

// ---- console errors land in a DOM element too (the browser test reads it) ----
const consoleErrors = [];
function recordError(msg) {
  consoleErrors.push(String(msg));
  const el = document.getElementById('console-errors');
  if (el) { el.textContent = consoleErrors.join('\n'); el.dataset.count = String(consoleErrors.length); }
}
window.addEventListener('error', (e) => recordError('error: ' + (e.message || e.type) + (e.filename ? ' at ' + e.filename + ':' + e.lineno : '')));
window.addEventListener('unhandledrejection', (e) => recordError('unhandled rejection: ' + (e.reason && e.reason.stack || e.reason)));
const origConsoleError = console.error.bind(console);
console.error = (...a) => { recordError(a.join(' ')); origConsoleError(...a); };

const $ = (id) => document.getElementById(id);
const SVGNS = 'http://www.w3.org/2000/svg';
const f2 = (v) => (v == null || !isFinite(v) ? '–' : Number(v).toFixed(2));
const f1 = (v) => (v == null || !isFinite(v) ? '–' : Number(v).toFixed(1));
const esc = (s) => String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
const status = (msg) => { $('status').textContent = msg; };

class ApiError extends Error {
  constructor(status, code, message) { super(message); this.status = status; this.code = code; }
}

// Fetch JSON; a non-2xx answer becomes an ApiError from the server's envelope.
async function api(path, opts) {
  const r = await fetch(path, opts);
  const text = await r.text();
  let body = null;
  try { body = text ? JSON.parse(text) : null; } catch (_) { body = null; }
  if (!r.ok) {
    const e = body && body.error;
    throw new ApiError(r.status, e ? e.code : 'http_' + r.status, e ? e.message : text.slice(0, 300) || r.statusText);
  }
  return body;
}

function showError(id, err) {
  const el = $(id);
  if (!err) { el.hidden = true; el.textContent = ''; delete el.dataset.code; return; }
  el.hidden = false;
  if (err instanceof ApiError) {
    el.dataset.code = err.code;
    el.textContent = `${err.status} ${err.code}: ${err.message}`;
  } else {
    el.dataset.code = 'client';
    el.textContent = String(err.message || err);
  }
}

function kv(dl, rows) {
  dl.innerHTML = rows.map(([k, v]) => `<dt>${esc(k)}</dt><dd>${v}</dd>`).join('');
}

// ---------------- the map component ----------------
const ARROW = 'M 13 0 L -6 -7 L -2 0 L -6 7 Z';

class MapView {
  constructor(container, title) {
    this.el = container;
    this.el.innerHTML = `<svg class="map" tabindex="0" role="application" aria-label="${esc(title)}: drag to pan, wheel or plus/minus to zoom, arrow keys to pan, 0 to fit"></svg>
      <div class="title"></div>
      <div class="ctl"><button type="button" data-z="in" aria-label="zoom in">+</button><button type="button" data-z="out" aria-label="zoom out">&minus;</button><button type="button" data-z="fit" aria-label="fit the map">&#x2922;</button></div>
      <div class="cursor" aria-hidden="true"></div>`;
    this.svg = this.el.querySelector('svg');
    this.titleEl = this.el.querySelector('.title');
    this.cursorEl = this.el.querySelector('.cursor');
    this.setTitle(title);
    this.bounds = [0, 0, 10, 10];
    this.image = null; // {href, bounds}
    this.layers = new Map(); // name -> (view) => svg markup
    this.s = 20; this.tx = 0; this.ty = 0;
    this.fitted = false;
    this.pick = null; // {onPick(pose)} while a pose is being picked
    this.drag = null;
    this.raf = 0;
    this.el.querySelectorAll('.ctl button').forEach((b) => b.addEventListener('click', () => {
      const z = b.dataset.z;
      if (z === 'fit') this.fit(); else this.zoomAt(z === 'in' ? 1.5 : 1 / 1.5, this.w / 2, this.h / 2);
    }));
    this.svg.addEventListener('wheel', (e) => {
      e.preventDefault();
      const r = this.svg.getBoundingClientRect();
      this.zoomAt(Math.exp(-e.deltaY * 0.0015), e.clientX - r.left, e.clientY - r.top);
    }, { passive: false });
    this.svg.addEventListener('pointerdown', (e) => this.onDown(e));
    this.svg.addEventListener('pointermove', (e) => this.onMove(e));
    this.svg.addEventListener('pointerup', (e) => this.onUp(e));
    this.svg.addEventListener('pointercancel', () => { this.drag = null; });
    this.svg.addEventListener('pointerleave', () => { this.cursorEl.textContent = ''; });
    this.svg.addEventListener('keydown', (e) => this.onKey(e));
    new ResizeObserver(() => this.resized()).observe(this.el);
  }

  setTitle(t) { this.titleEl.textContent = t; this.titleEl.hidden = !t; }
  get w() { return this.el.clientWidth || 300; }
  get h() { return this.el.clientHeight || 200; }
  toScreen(x, y) { return [this.tx + this.s * x, this.ty - this.s * y]; }
  toWorld(sx, sy) { return [(sx - this.tx) / this.s, (this.ty - sy) / this.s]; }
  // Viewport (client) coordinates of a world point: for tests and tools.
  worldToClient(x, y) {
    const r = this.svg.getBoundingClientRect();
    const [sx, sy] = this.toScreen(x, y);
    return { x: r.left + sx, y: r.top + sy };
  }

  // New bounds re-fit the view unless the user has zoomed or panned.
  setBounds(b) { this.bounds = b; if (!this.userMoved) this.fit(); else this.redraw(); }
  setImage(href, b) { this.image = { href, bounds: b }; this.setBounds(b); }

  fit() {
    const [x0, y0, x1, y1] = this.bounds;
    const L = 40, B = 22, T = 6, R = 44; // room for the axes and the buttons
    const W = Math.max(50, this.w - L - R), H = Math.max(50, this.h - B - T);
    this.s = Math.min(W / Math.max(x1 - x0, 1e-6), H / Math.max(y1 - y0, 1e-6));
    this.tx = L + (W - this.s * (x1 - x0)) / 2 - this.s * x0;
    this.ty = T + (H + this.s * (y1 - y0)) / 2 + this.s * y0;
    this.fitted = true;
    this.userMoved = false;
    this.redraw();
  }

  resized() {
    if (!this.w || !this.h) return;
    // Until the user zooms or pans, the map stays fitted to the view.
    if (!this.lastSize || !this.userMoved) { this.lastSize = [this.w, this.h]; this.fit(); return; }
    // Keep the world point at the centre where it was.
    const [ow, oh] = this.lastSize;
    const c = this.toWorld(ow / 2, oh / 2);
    this.lastSize = [this.w, this.h];
    this.tx = this.w / 2 - this.s * c[0];
    this.ty = this.h / 2 + this.s * c[1];
    this.redraw();
  }

  zoomAt(f, sx, sy) {
    this.userMoved = true;
    const [wx, wy] = this.toWorld(sx, sy);
    this.s = Math.min(5000, Math.max(0.05, this.s * f));
    this.tx = sx - this.s * wx;
    this.ty = sy + this.s * wy;
    this.redraw();
  }

  pan(dx, dy) { this.userMoved = true; this.tx += dx; this.ty += dy; this.redraw(); }

  onKey(e) {
    const step = 60;
    const k = e.key;
    if (k === 'ArrowLeft') this.pan(step, 0);
    else if (k === 'ArrowRight') this.pan(-step, 0);
    else if (k === 'ArrowUp') this.pan(0, step);
    else if (k === 'ArrowDown') this.pan(0, -step);
    else if (k === '+' || k === '=') this.zoomAt(1.5, this.w / 2, this.h / 2);
    else if (k === '-' || k === '_') this.zoomAt(1 / 1.5, this.w / 2, this.h / 2);
    else if (k === '0') this.fit();
    else if (k === 'Escape' && this.pick) { this.pick.cancel(); }
    else return;
    e.preventDefault();
  }

  local(e) { const r = this.svg.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }

  onDown(e) {
    if (e.button !== 0) return;
    this.svg.focus({ preventScroll: true });
    const [sx, sy] = this.local(e);
    this.drag = { sx, sy, tx: this.tx, ty: this.ty, moved: false, picking: !!this.pick, world: this.toWorld(sx, sy) };
    this.svg.setPointerCapture(e.pointerId);
  }

  onMove(e) {
    const [sx, sy] = this.local(e);
    const [wx, wy] = this.toWorld(sx, sy);
    this.cursorEl.textContent = `x ${wx.toFixed(2)} m, y ${wy.toFixed(2)} m`;
    const d = this.drag;
    if (!d) return;
    if (Math.hypot(sx - d.sx, sy - d.sy) > 5) d.moved = true;
    if (d.picking) {
      if (d.moved) {
        d.yaw = Math.atan2(-(sy - d.sy), sx - d.sx) * 180 / Math.PI;
        this.layers.set('pickpreview', () => this.arrow(d.world[0], d.world[1], d.yaw, '#f59f00', 1));
        this.redraw();
      }
    } else if (d.moved) {
      this.userMoved = true;
      this.tx = d.tx + (sx - d.sx);
      this.ty = d.ty + (sy - d.sy);
      this.redraw();
    }
  }

  onUp() {
    const d = this.drag;
    this.drag = null;
    if (!d) return;
    if (d.picking && this.pick) {
      this.layers.delete('pickpreview');
      const yaw = d.moved && d.yaw != null ? Math.round(d.yaw * 10) / 10 : null;
      this.pick.done({ x: d.world[0], y: d.world[1], yaw_deg: yaw });
    }
  }

  setPicking(p) { this.pick = p; this.svg.classList.toggle('picking', !!p); }
  layer(name, fn) { if (fn) this.layers.set(name, fn); else this.layers.delete(name); this.redraw(); }

  redraw() {
    if (this.raf) return;
    this.raf = requestAnimationFrame(() => { this.raf = 0; this.draw(); });
  }

  // An arrow at a world pose, `size` scales it (pixels, not metres).
  arrow(x, y, yawDeg, color, size, extra) {
    const [sx, sy] = this.toScreen(x, y);
    const k = size || 1;
    return `<path d="${ARROW}" fill="${color}" stroke="#fff" stroke-width="1.2" transform="translate(${sx.toFixed(1)},${sy.toFixed(1)}) rotate(${(-yawDeg).toFixed(2)}) scale(${k})" ${extra || ''}/>`;
  }

  polyline(pts, attrs) {
    if (!pts.length) return '';
    const d = pts.map((p) => { const [sx, sy] = this.toScreen(p[0], p[1]); return `${sx.toFixed(1)},${sy.toFixed(1)}`; }).join(' ');
    return `<polyline points="${d}" fill="none" ${attrs}/>`;
  }

  circle(x, y, rMetres, attrs) {
    const [sx, sy] = this.toScreen(x, y);
    return `<circle cx="${sx.toFixed(1)}" cy="${sy.toFixed(1)}" r="${Math.max(0.5, rMetres * this.s).toFixed(1)}" ${attrs}/>`;
  }

  dot(x, y, rPx, attrs) {
    const [sx, sy] = this.toScreen(x, y);
    return `<circle cx="${sx.toFixed(1)}" cy="${sy.toFixed(1)}" r="${rPx}" ${attrs}/>`;
  }

  label(x, y, text, dx, dy, color) {
    const [sx, sy] = this.toScreen(x, y);
    return `<text x="${(sx + (dx || 0)).toFixed(1)}" y="${(sy + (dy || 0)).toFixed(1)}" class="lbl" fill="${color || '#1b1f24'}" stroke="#fff" stroke-width="3" paint-order="stroke" font-size="12">${esc(text)}</text>`;
  }

  axes() {
    const W = this.w, H = this.h;
    const target = 80 / this.s; // ~80 px between ticks
    const p = Math.pow(10, Math.floor(Math.log10(target)));
    const step = [1, 2, 5, 10].map((m) => m * p).find((v) => v >= target) || 10 * p;
    const [wx0, wy1] = this.toWorld(0, 0);
    const [wx1, wy0] = this.toWorld(W, H);
    let out = `<rect x="0" y="${H - 20}" width="${W}" height="20" fill="rgba(255,255,255,.85)"/><rect x="0" y="0" width="38" height="${H}" fill="rgba(255,255,255,.85)"/>`;
    const fmt = (v) => (Math.abs(v) < 1e-9 ? '0' : step < 1 ? v.toFixed(Math.ceil(-Math.log10(step))) : String(Math.round(v)));
    for (let v = Math.ceil(wx0 / step) * step; v <= wx1; v += step) {
      const [sx] = this.toScreen(v, 0);
      if (sx < 40) continue;
      out += `<line x1="${sx.toFixed(1)}" y1="${H - 20}" x2="${sx.toFixed(1)}" y2="${H - 14}" stroke="#5b6470"/><text x="${sx.toFixed(1)}" y="${H - 4}" text-anchor="middle" font-size="11" fill="#1b1f24">${fmt(v)}</text>`;
    }
    for (let v = Math.ceil(wy0 / step) * step; v <= wy1; v += step) {
      const [, sy] = this.toScreen(0, v);
      if (sy > H - 22) continue;
      out += `<line x1="32" y1="${sy.toFixed(1)}" x2="38" y2="${sy.toFixed(1)}" stroke="#5b6470"/><text x="30" y="${(sy + 4).toFixed(1)}" text-anchor="end" font-size="11" fill="#1b1f24">${fmt(v)}</text>`;
    }
    out += `<text x="4" y="${H - 4}" font-size="11" fill="#5b6470">m</text>`;
    return out;
  }

  draw() {
    let out = '';
    if (this.image) {
      const [x0, y0, x1, y1] = this.image.bounds;
      const [sx, sy] = this.toScreen(x0, y1);
      out += `<image href="${this.image.href}" x="${sx.toFixed(1)}" y="${sy.toFixed(1)}" width="${(this.s * (x1 - x0)).toFixed(1)}" height="${(this.s * (y1 - y0)).toFixed(1)}" preserveAspectRatio="none" style="image-rendering:pixelated"/>`;
    } else {
      const [x0, y0, x1, y1] = this.bounds;
      const [sx, sy] = this.toScreen(x0, y1);
      out += `<rect x="${sx}" y="${sy}" width="${this.s * (x1 - x0)}" height="${this.s * (y1 - y0)}" fill="#fff" stroke="#ccc"/>`;
    }
    for (const fn of this.layers.values()) out += fn(this);
    out += this.axes();
    this.svg.innerHTML = out;
  }
}

// ---------------- app state ----------------
const app = {
  config: null,
  mapInfo: null,
  states: null, // {x, y, yaw_deg}
  db: null,
  main: null,
  second: null,
  plan: { start: null, goal: null }, // {kind:'pose'|'state', pose, state, label}
  localized: null,
  ep: { rows: [], episodes: new Map(), sel: null, cmp: null, step: 0, timer: 0, live: null },
};
window.vloc = app;

// ---------------- tabs (WAI-ARIA pattern: arrow keys move between tabs) ----------------
const tabs = Array.from(document.querySelectorAll('[role=tab]'));
function selectTab(tab, focus) {
  for (const t of tabs) {
    const on = t === tab;
    t.setAttribute('aria-selected', String(on));
    t.tabIndex = on ? 0 : -1;
    $(t.getAttribute('aria-controls')).hidden = !on;
  }
  if (focus) tab.focus();
  const name = tab.id.replace('tab-', '');
  document.body.dataset.tab = name;
  if (location.hash !== '#' + name) history.replaceState(null, '', '#' + name);
  status('');
  if (name !== 'plan') stopPicking();
  if (name !== 'episodes') showSecond(false);
  else if (app.ep.cmp) showSecond(true);
  if (app.main) app.main.redraw();
}
tabs.forEach((t) => {
  t.addEventListener('click', () => selectTab(t));
  t.addEventListener('keydown', (e) => {
    const i = tabs.indexOf(t);
    let j = null;
    if (e.key === 'ArrowRight') j = (i + 1) % tabs.length;
    else if (e.key === 'ArrowLeft') j = (i - 1 + tabs.length) % tabs.length;
    else if (e.key === 'Home') j = 0;
    else if (e.key === 'End') j = tabs.length - 1;
    if (j != null) { e.preventDefault(); selectTab(tabs[j], true); }
  });
});

function showSecond(on) {
  $('map-second').hidden = !on;
  $('maps').classList.toggle('two', on);
  if (on && app.second) app.second.resized();
}

// ---------------- the map tab ----------------
async function loadStates() {
  if (!app.states) app.states = await api('/map/states');
  return app.states;
}

function statesLayer(v) {
  const st = app.states;
  if (!st) return '';
  // One path of zero-length segments with round caps: thousands of dots in one element.
  const seen = new Set();
  let d = '';
  for (let i = 0; i < st.count; i++) {
    const key = st.x[i] + ',' + st.y[i];
    if (seen.has(key)) continue;
    seen.add(key);
    const [sx, sy] = v.toScreen(st.x[i], st.y[i]);
    if (sx < -5 || sy < -5 || sx > v.w + 5 || sy > v.h + 5) continue;
    d += `M${sx.toFixed(1)} ${sy.toFixed(1)}h0`;
  }
  const r = Math.max(2, Math.min(6, v.s * 0.12));
  return `<path d="${d}" stroke="#4c6ef5" stroke-opacity=".55" stroke-width="${r}" stroke-linecap="round" data-layer="states" data-count="${seen.size}"/>`;
}

function dbLayer(v) {
  if (!app.db) return '';
  let out = '';
  const k = Math.max(0.35, Math.min(0.8, v.s / 60));
  for (const e of app.db) out += v.arrow(e.x, e.y, e.yaw_deg, '#868e96', k, 'opacity=".6"');
  return `<g data-layer="db">${out}</g>`;
}

$('show-states').addEventListener('change', async (e) => {
  showError('map-error', null);
  if (!e.target.checked) { app.main.layer('states', null); return; }
  try { await loadStates(); app.main.layer('states', statesLayer); status(`${app.states.count} graph states`); }
  catch (err) { e.target.checked = false; showError('map-error', err); }
});
$('show-db').addEventListener('change', async (e) => {
  showError('map-error', null);
  if (!e.target.checked) { app.main.layer('db', null); return; }
  try {
    if (!app.db) app.db = (await api('/database')).entries;
    app.main.layer('db', dbLayer);
    status(`${app.db.length} database images`);
  } catch (err) { e.target.checked = false; showError('map-error', err); }
});

// ---------------- localize ----------------
async function localizeBlob(blob, label) {
  showError('loc-error', null);
  const params = new URLSearchParams();
  const k = parseInt($('loc-k').value, 10);
  if (k > 0) params.set('k', String(k));
  if ($('loc-est').value) params.set('estimator', $('loc-est').value);
  const ct = blob.type === 'image/png' || blob.type === 'image/jpeg' ? blob.type : 'image/jpeg';
  status('localizing ' + label + '…');
  const q = $('loc-query');
  if (q.dataset.url) URL.revokeObjectURL(q.dataset.url);
  q.dataset.url = URL.createObjectURL(blob);
  q.src = q.dataset.url;
  let r;
  try {
    r = await api('/localize?' + params, { method: 'POST', headers: { 'content-type': ct }, body: blob });
  } catch (err) {
    showError('loc-error', err);
    status('localization failed');
    return;
  }
  app.localized = { resp: r, label };
  renderLocalized();
  status(`localized ${label}: ${r.estimator}, ${f1(r.timing_ms.total)} ms`);
}

function renderLocalized() {
  const { resp: r, label } = app.localized;
  $('loc-out').hidden = false;
  const res = $('loc-result');
  Object.assign(res.dataset, { x: String(r.x), y: String(r.y), yaw: String(r.yaw_deg), score: String(r.score), estimator: r.estimator, state: r.state == null ? '' : String(r.state) });
  kv(res, [
    ['image', esc(label)],
    ['pose', `<span id="loc-pose">x ${f2(r.x)} m, y ${f2(r.y)} m, yaw ${f1(r.yaw_deg)}&deg;</span>`],
    ['estimator', `<span id="loc-estimator">${esc(r.estimator)}</span>`],
    ['confidence', `<meter min="0" max="1" value="${r.score}" aria-label="confidence"></meter> ${f2(r.score)}`],
    ['graph state', r.state == null ? 'no map' : String(r.state)],
  ]);
  const t = r.timing_ms;
  $('loc-timing').innerHTML = '<tr>' + ['decode', 'queue', 'forward', 'search', 'total'].map((k) => `<th scope="col">${k}</th>`).join('') + '<th scope="col">batch</th></tr><tr>'
    + ['decode', 'queue', 'forward', 'search', 'total'].map((k) => `<td>${f2(t[k])}</td>`).join('') + `<td>${t.batch_size}</td></tr>`;
  $('loc-kshown').textContent = String(r.matches.length);
  const ol = $('loc-matches');
  ol.innerHTML = r.matches.map((m, i) => `<li tabindex="0" data-i="${i}" data-id="${m.id}"><img loading="lazy" src="/database/${m.id}/image" alt="database image ${m.id}, match ${i + 1}">
     #${i + 1} sim ${m.similarity.toFixed(3)}<br>${f1(m.x)}, ${f1(m.y)}, ${f1(m.yaw_deg)}&deg;</li>`).join('');
  ol.querySelectorAll('li').forEach((li) => {
    const hi = (on) => { app.hiMatch = on ? Number(li.dataset.i) : null; li.classList.toggle('hi', on); app.main.redraw(); };
    li.addEventListener('mouseenter', () => hi(true)); li.addEventListener('mouseleave', () => hi(false));
    li.addEventListener('focus', () => hi(true)); li.addEventListener('blur', () => hi(false));
  });
  app.main.layer('localize', locLayer);
}

function locLayer(v) {
  if (!app.localized || document.body.dataset.tab !== 'localize') return '';
  const r = app.localized.resp;
  let out = '';
  r.matches.forEach((m, i) => {
    const hi = app.hiMatch === i;
    out += v.arrow(m.x, m.y, m.yaw_deg, hi ? '#e67700' : '#f08c00', hi ? 1.1 : 0.75, `opacity="${hi ? 1 : 0.8}" data-match="${i}"`);
    out += v.label(m.x, m.y, String(i + 1), 8, -8, '#a35200');
  });
  out += v.arrow(r.x, r.y, r.yaw_deg, '#d9480f', 1.6, 'id="loc-arrow"');
  out += v.label(r.x, r.y, `${r.estimator} ${f2(r.score)}`, 12, 18, '#d9480f');
  return out;
}

$('loc-file').addEventListener('change', (e) => { const f = e.target.files[0]; if (f) localizeBlob(f, f.name); });
const drop = $('loc-drop');
['dragenter', 'dragover'].forEach((t) => drop.addEventListener(t, (e) => { e.preventDefault(); drop.classList.add('over'); }));
['dragleave', 'drop'].forEach((t) => drop.addEventListener(t, (e) => { e.preventDefault(); drop.classList.remove('over'); }));
drop.addEventListener('drop', (e) => { const f = e.dataTransfer.files[0]; if (f) localizeBlob(f, f.name); });
$('loc-db-go').addEventListener('click', async () => {
  showError('loc-error', null);
  const id = parseInt($('loc-db-id').value, 10);
  try {
    const r = await fetch(`/database/${id}/image?full=true`);
    if (!r.ok) { const b = await r.json().catch(() => null); throw new ApiError(r.status, b ? b.error.code : 'http', b ? b.error.message : r.statusText); }
    await localizeBlob(await r.blob(), `database image #${id}`);
  } catch (err) { showError('loc-error', err); }
});
function useLocalized(role) {
  if (!app.localized) return;
  const r = app.localized.resp;
  const place = r.state != null
    ? { kind: 'state', state: r.state, pose: { x: r.x, y: r.y, yaw_deg: r.yaw_deg }, label: `${app.localized.label} (state ${r.state})` }
    : { kind: 'pose', pose: { x: r.x, y: r.y, yaw_deg: r.yaw_deg }, label: app.localized.label };
  setPlace(role, place);
  selectTab($('tab-plan'));
  maybePlan();
}
$('loc-as-start').addEventListener('click', () => useLocalized('start'));
$('loc-as-goal').addEventListener('click', () => useLocalized('goal'));

// ---------------- plan ----------------
function setPlace(role, place) {
  app.plan[role] = place;
  $(role + '-x').value = place ? place.pose.x.toFixed(2) : '';
  $(role + '-y').value = place ? place.pose.y.toFixed(2) : '';
  $(role + '-yaw').value = place ? String(Math.round(place.pose.yaw_deg * 10) / 10) : '0';
  $(role + '-src').textContent = place ? (place.kind === 'state' ? 'from ' + place.label : `pose (${f2(place.pose.x)}, ${f2(place.pose.y)}, ${f1(place.pose.yaw_deg)}°)`) : '';
  app.main.layer('plan', planLayer);
}

function stopPicking() {
  for (const r of ['start', 'goal']) $('pick-' + r).setAttribute('aria-pressed', 'false');
  if (app.main) app.main.setPicking(null);
}

function startPicking(role) {
  stopPicking();
  $('pick-' + role).setAttribute('aria-pressed', 'true');
  status(`click the map to set the ${role} (drag to set its heading; Esc cancels)`);
  app.main.setPicking({
    done: (p) => {
      setPlace(role, { kind: 'pose', pose: { x: p.x, y: p.y, yaw_deg: p.yaw_deg == null ? 0 : p.yaw_deg }, label: 'map' });
      stopPicking();
      if (role === 'start' && !app.plan.goal) startPicking('goal');
      else maybePlan();
    },
    cancel: () => { stopPicking(); status(''); },
  });
  app.main.svg.focus({ preventScroll: true });
}
$('pick-start').addEventListener('click', () => ($('pick-start').getAttribute('aria-pressed') === 'true' ? stopPicking() : startPicking('start')));
$('pick-goal').addEventListener('click', () => ($('pick-goal').getAttribute('aria-pressed') === 'true' ? stopPicking() : startPicking('goal')));
for (const role of ['start', 'goal']) {
  for (const f of ['x', 'y', 'yaw']) {
    $(`${role}-${f}`).addEventListener('change', () => {
      const x = parseFloat($(role + '-x').value), y = parseFloat($(role + '-y').value), yaw = parseFloat($(role + '-yaw').value) || 0;
      if (isFinite(x) && isFinite(y)) setPlace(role, { kind: 'pose', pose: { x, y, yaw_deg: yaw }, label: 'typed' });
    });
  }
}

function placeJson(p) {
  return p.kind === 'state' ? { state: p.state } : { pose: { x: p.pose.x, y: p.pose.y, yaw_deg: p.pose.yaw_deg } };
}

function maybePlan() { if (app.plan.start && app.plan.goal) runPlan(); }

async function runPlan() {
  showError('plan-error', null);
  const { start, goal } = app.plan;
  if (!start || !goal) { showError('plan-error', new Error('set a start and a goal first')); return; }
  const req = { from: placeJson(start), to: placeJson(goal) };
  const res = $('plan-result');
  res.dataset.request = JSON.stringify(req);
  app.planResp = null;
  status('planning…');
  try {
    app.planResp = await api('/plan', { method: 'POST', headers: { 'content-type': 'application/json' }, body: res.dataset.request });
  } catch (err) {
    res.hidden = true;
    showError('plan-error', err);
    $('plan-error').dataset.request = res.dataset.request;
    app.main.layer('plan', planLayer);
    status('no plan');
    return;
  }
  const p = app.planResp;
  res.hidden = false;
  Object.assign(res.dataset, { steps: String(p.actions.length), length: String(p.length_m), from: String(p.from_state), to: String(p.to_state) });
  kv($('plan-summary'), [
    ['actions', `<span id="plan-nsteps">${p.actions.length}</span>`],
    ['length', `${f2(p.length_m)} m`],
    ['states', `${p.from_state} &rarr; ${p.to_state}`],
    ['planner', `${p.timing_ms.plan.toFixed(3)} ms (request ${f2(p.timing_ms.total)} ms)`],
  ]);
  // forward x3, turn_left, ... : run-length groups read better than 100 lines.
  const groups = [];
  for (const a of p.actions) { const g = groups[groups.length - 1]; if (g && g[0] === a) g[1]++; else groups.push([a, 1]); }
  $('plan-compact').textContent = groups.map(([a, n]) => (n > 1 ? `${a} ×${n}` : a)).join(', ') || '(already there)';
  $('plan-steps').innerHTML = p.actions.map((a, i) => `<li>${esc(a)} <span class="hint">→ state ${p.path[i + 1].state}</span></li>`).join('');
  app.main.layer('plan', planLayer);
  status(`planned ${p.actions.length} actions, ${f2(p.length_m)} m in ${p.timing_ms.plan.toFixed(3)} ms`);
}
$('plan-go').addEventListener('click', runPlan);
$('plan-clear').addEventListener('click', () => {
  setPlace('start', null); setPlace('goal', null); app.planResp = null;
  $('plan-result').hidden = true; showError('plan-error', null); stopPicking();
});

function planLayer(v) {
  if (document.body.dataset.tab !== 'plan') return '';
  let out = '';
  const p = app.planResp;
  if (p) {
    out += v.polyline(p.path.map((q) => [q.x, q.y]), `stroke="#2b8a3e" stroke-width="4" stroke-linejoin="round" stroke-opacity=".85" id="plan-path" data-points="${p.path.length}"`);
    // Each turn in place is a small ring; moves are the polyline's segments.
    p.actions.forEach((a, i) => {
      const q = p.path[i];
      if (a.startsWith('turn')) out += v.dot(q.x, q.y, 5, 'fill="none" stroke="#2b8a3e" stroke-width="2"');
    });
    const k = Math.max(0.5, Math.min(1, v.s / 40));
    p.path.forEach((q) => { out += v.arrow(q.x, q.y, q.yaw_deg, '#2b8a3e', 0.45 * k, 'opacity=".7"'); });
  }
  const s = app.plan.start, g = app.plan.goal;
  if (s) { out += v.arrow(s.pose.x, s.pose.y, s.pose.yaw_deg, '#1c7ed6', 1.3, 'id="plan-start"'); out += v.label(s.pose.x, s.pose.y, 'start', 12, -10, '#1c7ed6'); }
  if (g) { out += v.arrow(g.pose.x, g.pose.y, g.pose.yaw_deg, '#c2255c', 1.3, 'id="plan-goal"'); out += v.label(g.pose.x, g.pose.y, 'goal', 12, -10, '#c2255c'); }
  return out;
}

// ---------------- episodes ----------------
// Rows of trajectories.jsonl are read tolerantly: unknown fields are ignored, missing ones
// default, so a report written by a newer vloc still plays.
function normRow(o, i) {
  const arr3 = (a) => (Array.isArray(a) && a.length >= 2 ? [Number(a[0]), Number(a[1]), Number(a[2] || 0)] : null);
  const outcome = o.outcome || {};
  return {
    key: `${o.episode_id}|${o.agent}|${i}`,
    episode_id: String(o.episode_id != null ? o.episode_id : i),
    agent: String(o.agent || 'agent'),
    difficulty: o.difficulty || null,
    success: !!outcome.success,
    success_stop: !!outcome.success_stop,
    steps: outcome.steps != null ? outcome.steps : o.episode_steps,
    spl: outcome.spl,
    path_length_m: outcome.path_length_m,
    episode_steps: o.episode_steps,
    reached_step: o.reached_step,
    stop_step: o.stop_step,
    trajectory: (o.trajectory || []).map(arr3).filter(Boolean),
    actions: o.actions || [],
    replans: (o.replans || []).map((r) => ({ step: r.step | 0, reason: r.reason || '', estimate: arr3(r.estimate), truth: arr3(r.truth), error_m: r.error_m, yaw_error_deg: r.yaw_error_deg, belief: r.belief })),
    blocked: o.blocked,
    goal_loc_error_m: o.goal_loc_error_m,
    error: o.error || null,
    goal: null,
    live: false,
  };
}

function parseJsonl(text, what) {
  const rows = [];
  text.split('\n').forEach((line, n) => {
    if (!line.trim()) return;
    try { rows.push(normRow(JSON.parse(line), rows.length)); }
    catch (e) { throw new Error(`${what} line ${n + 1}: not a JSON object (${e.message})`); }
  });
  return rows;
}

function setEpisodeSet(set) {
  app.ep.episodes = new Map();
  for (const e of (set && set.episodes) || []) app.ep.episodes.set(String(e.episode_id), e);
}

function goalOf(row) {
  const e = app.ep.episodes.get(row.episode_id);
  if (!e || !e.goals || !e.goals.length) return row.goal;
  const g = e.goals[0];
  return { x: g.position[0], y: g.position[1], yaw_deg: e.goal_yaw_deg, radius: g.radius };
}

function loadRows(rows, source) {
  app.ep.rows = rows;
  $('ep-browser').hidden = false;
  const agents = [...new Set(rows.map((r) => r.agent))];
  const bins = [...new Set(rows.map((r) => r.difficulty || 'none'))];
  $('ep-agent').innerHTML = '<option value="">all</option>' + agents.map((a) => `<option>${esc(a)}</option>`).join('');
  $('ep-bin').innerHTML = '<option value="">all</option>' + bins.map((b) => `<option>${esc(b)}</option>`).join('');
  filterEpisodes();
  // Without a map image the view frames the trajectories.
  if (!app.mapInfo) {
    const pts = rows.flatMap((r) => r.trajectory);
    if (pts.length) {
      const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
      const b = [Math.min(...xs) - 2, Math.min(...ys) - 2, Math.max(...xs) + 2, Math.max(...ys) + 2];
      app.main.setBounds(b); app.second.setBounds(b);
    }
  }
  status(`${rows.length} episode runs from ${source}`);
  const list = $('ep-list');
  if (list.options.length) { list.selectedIndex = 0; selectEpisode(); }
}

function filterEpisodes() {
  const a = $('ep-agent').value, b = $('ep-bin').value, o = $('ep-outcome').value;
  const rows = app.ep.rows.filter((r) => (!a || r.agent === a) && (!b || (r.difficulty || 'none') === b) && (!o || (o === 'success') === r.success));
  $('ep-count').textContent = String(rows.length);
  $('ep-list').innerHTML = rows.map((r) => `<option value="${esc(r.key)}">${esc(r.episode_id)} · ${esc(r.agent)} · ${r.difficulty || '–'} · ${r.live ? 'live' : r.success ? 'success' : 'failure'} · ${r.trajectory.length ? r.trajectory.length - 1 : r.actions.length} steps</option>`).join('');
}
['ep-agent', 'ep-bin', 'ep-outcome'].forEach((id) => $(id).addEventListener('change', filterEpisodes));
$('ep-list').addEventListener('change', selectEpisode);

function rowByKey(k) { return app.ep.rows.find((r) => r.key === k) || null; }

function selectEpisode() {
  const row = rowByKey($('ep-list').value);
  if (!row) return;
  pause();
  app.ep.sel = row;
  const others = app.ep.rows.filter((r) => r.episode_id === row.episode_id && r.key !== row.key);
  const cmp = $('ep-compare');
  const keep = cmp.value;
  cmp.innerHTML = '<option value="">(none)</option>' + others.map((r) => `<option value="${esc(r.key)}">${esc(r.agent)} (${r.success ? 'success' : 'failure'})</option>`).join('');
  cmp.value = others.some((r) => r.key === keep) ? keep : (others.find((r) => r.agent === (rowByKey(keep) || {}).agent) || {}).key || '';
  selectCompare();
  const max = Math.max(stepsOf(row), app.ep.cmp ? stepsOf(app.ep.cmp) : 0);
  $('ep-step').max = String(max);
  $('ep-step-max').textContent = String(max);
  $('ep-player').hidden = false;
  $('ep-replans').innerHTML = row.replans.map((r, i) => `<li data-step="${r.step}" data-i="${i}" tabindex="0">step ${r.step}: ${esc(r.reason)}${r.error_m != null ? `, error ${f2(r.error_m)} m` : ''}</li>`).join('') || '<li>none recorded</li>';
  $('ep-replans').querySelectorAll('li[data-step]').forEach((li) => {
    const go = () => setStep(Number(li.dataset.step));
    li.addEventListener('click', go);
    li.addEventListener('keydown', (e) => { if (e.key === 'Enter') go(); });
  });
  app.main.setTitle(`${row.agent} · ${row.episode_id}`);
  setStep(0);
}

function selectCompare() {
  app.ep.cmp = rowByKey($('ep-compare').value);
  showSecond(!!app.ep.cmp && document.body.dataset.tab === 'episodes');
  if (app.ep.cmp) { app.second.setTitle(`${app.ep.cmp.agent} · ${app.ep.cmp.episode_id}`); app.second.layer('episode', (v) => episodeLayer(v, app.ep.cmp, '#7b2cbf')); }
  if (app.ep.sel) {
    const max = Math.max(stepsOf(app.ep.sel), app.ep.cmp ? stepsOf(app.ep.cmp) : 0);
    $('ep-step').max = String(max); $('ep-step-max').textContent = String(max);
    setStep(Math.min(app.ep.step, max));
  }
}
$('ep-compare').addEventListener('change', selectCompare);

function stepsOf(row) { return row.trajectory.length ? row.trajectory.length - 1 : row.actions.length; }

// The re-plan in force at step k: the last one at or before it.
function replanAt(row, k) {
  let cur = null;
  for (const r of row.replans) { if (r.step <= k) cur = r; else break; }
  return cur;
}

function poseAt(row, k) {
  if (!row.trajectory.length) return null;
  return row.trajectory[Math.min(k, row.trajectory.length - 1)];
}

function stateHtml(row, k, id) {
  const kk = Math.min(k, stepsOf(row));
  const p = poseAt(row, kk);
  const rp = replanAt(row, kk);
  const goal = goalOf(row);
  const dist = p && goal ? Math.hypot(p[0] - goal.x, p[1] - goal.y) : null;
  const rows = [
    ['agent', esc(row.agent)],
    ['step', `${kk} / ${stepsOf(row)}`],
    ['true pose', p ? `<span class="pose">x ${f2(p[0])}, y ${f2(p[1])}, ${f1(p[2])}&deg;</span>` : 'not known (live episode)'],
    ['next action', esc(row.actions[kk] || (kk >= stepsOf(row) ? 'end' : '–'))],
    ['estimate', rp && rp.estimate ? `x ${f2(rp.estimate[0])}, y ${f2(rp.estimate[1])}, ${f1(rp.estimate[2])}&deg; (step ${rp.step}${rp.error_m != null ? `, error ${f2(rp.error_m)} m` : ''})` : '–'],
    ['last re-plan', rp ? `step ${rp.step}: ${esc(rp.reason)}` : '–'],
    ['belief', rp && rp.belief ? `${beliefPoints(rp.belief).length} weighted states (drawn)` : 'not recorded'],
    ['goal', goal ? `x ${f2(goal.x)}, y ${f2(goal.y)}${goal.radius != null ? `, radius ${f2(goal.radius)} m` : ''}${dist != null ? ` (${f2(dist)} m away)` : ''}` : 'unknown (open episodes.json too)'],
    ['outcome', row.live ? 'live' : `${row.success ? 'success' : 'failure'}${row.success_stop ? ' with stop' : ''}, reached ${row.reached_step != null ? 'at step ' + row.reached_step : 'never'}, stop ${row.stop_step != null ? 'at step ' + row.stop_step : 'never'}`],
  ];
  if (row.error) rows.push(['error', esc(row.error)]);
  const data = p ? `data-step="${kk}" data-x="${p[0]}" data-y="${p[1]}" data-yaw="${p[2]}"` : `data-step="${kk}"`;
  return `<div><h4>${esc(row.agent)}</h4><dl class="kv" id="${id}" ${data} data-replans="${row.replans.filter((r) => r.step <= kk).length}">${rows.map(([a, b]) => `<dt>${a}</dt><dd>${b}</dd>`).join('')}</dl></div>`;
}

// Belief as drawn points: [{x, y, p}] or [[x, y, p]] (fields the report may carry).
function beliefPoints(b) {
  if (!Array.isArray(b)) return [];
  return b.map((e) => (Array.isArray(e) ? { x: e[0], y: e[1], p: e[e.length - 1] } : { x: e.x, y: e.y, p: e.p != null ? e.p : e.weight })).filter((e) => isFinite(e.x) && isFinite(e.y) && isFinite(e.p));
}

function episodeLayer(v, row, color) {
  if (!row || document.body.dataset.tab !== 'episodes') return '';
  const k = Math.min(app.ep.step, stepsOf(row));
  let out = '';
  const goal = goalOf(row);
  if (goal) {
    if (goal.radius != null) out += v.circle(goal.x, goal.y, goal.radius, 'fill="#2b8a3e" fill-opacity=".08" stroke="#2b8a3e" stroke-dasharray="6 4" stroke-width="1.5" data-layer="success-radius"');
    out += v.dot(goal.x, goal.y, 7, 'fill="#2b8a3e" stroke="#fff" stroke-width="2" data-layer="goal"');
    out += v.label(goal.x, goal.y, 'goal', 10, -10, '#2b8a3e');
  }
  const rp = replanAt(row, k);
  if (rp && rp.belief) {
    const pts = beliefPoints(rp.belief);
    const pmax = Math.max(...pts.map((q) => q.p), 1e-9);
    for (const q of pts) out += v.dot(q.x, q.y, 2 + 6 * Math.sqrt(q.p / pmax), `fill="#f59f00" fill-opacity="${(0.25 + 0.6 * q.p / pmax).toFixed(2)}"`);
  }
  if (row.trajectory.length) {
    out += v.polyline(row.trajectory.map((p) => [p[0], p[1]]), `stroke="${color}" stroke-opacity=".22" stroke-width="3"`);
    out += v.polyline(row.trajectory.slice(0, k + 1).map((p) => [p[0], p[1]]), `stroke="${color}" stroke-width="3" stroke-linejoin="round"`);
  }
  for (const r of row.replans) {
    if (r.step > k || !r.truth) continue;
    out += v.dot(r.truth[0], r.truth[1], 4, `fill="#fff" stroke="${r.reason === 'loop' ? '#c92a2a' : r.reason === 'invalid' ? '#e67700' : '#495057'}" stroke-width="2"`);
  }
  if (rp && rp.estimate) {
    if (rp.truth) out += `<g opacity=".9">${v.polyline([[rp.truth[0], rp.truth[1]], [rp.estimate[0], rp.estimate[1]]], 'stroke="#d9480f" stroke-dasharray="4 3" stroke-width="1.5"')}</g>`;
    out += v.arrow(rp.estimate[0], rp.estimate[1], rp.estimate[2], '#d9480f', 1.1, 'data-layer="estimate"');
  }
  if (row.live) {
    const ests = row.replans.filter((r) => r.step <= k && r.estimate).map((r) => [r.estimate[0], r.estimate[1]]);
    out += v.polyline(ests, 'stroke="#d9480f" stroke-opacity=".5" stroke-width="2"');
  }
  const p = poseAt(row, k);
  if (p) out += v.arrow(p[0], p[1], p[2], color, 1.4, 'data-layer="truth"');
  return out;
}

function setStep(k) {
  const max = Number($('ep-step').max);
  k = Math.max(0, Math.min(max, k | 0));
  app.ep.step = k;
  $('ep-step').value = String(k);
  $('ep-step-out').textContent = String(k);
  const row = app.ep.sel;
  if (!row) return;
  const cols = $('ep-cols');
  cols.classList.toggle('two', !!app.ep.cmp);
  cols.innerHTML = stateHtml(row, k, 'ep-state') + (app.ep.cmp ? stateHtml(app.ep.cmp, k, 'ep-state-cmp') : '')
    + '<p class="legend"><span class="sw" style="background:#0b63c5"></span>true pose <span class="sw" style="background:#d9480f"></span>estimate <span class="sw" style="background:#2b8a3e"></span>goal, success radius <span class="sw" style="background:#f59f00"></span>belief</p>';
  const rp = replanAt(row, k);
  $('ep-replans').querySelectorAll('li[data-step]').forEach((li) => li.classList.toggle('cur', !!rp && Number(li.dataset.i) === row.replans.indexOf(rp)));
  app.main.layer('episode', (v) => episodeLayer(v, row, '#0b63c5'));
  if (app.ep.cmp) app.second.redraw();
}
$('ep-step').addEventListener('input', (e) => setStep(Number(e.target.value)));
$('ep-first').addEventListener('click', () => setStep(0));
$('ep-prev').addEventListener('click', () => setStep(app.ep.step - 1));
$('ep-next').addEventListener('click', () => setStep(app.ep.step + 1));
$('ep-last').addEventListener('click', () => setStep(Number($('ep-step').max)));

function pause() {
  if (app.ep.timer) clearInterval(app.ep.timer);
  app.ep.timer = 0;
  $('ep-play').innerHTML = '&#x25B6;';
  $('ep-play').setAttribute('aria-label', 'play');
  $('ep-player').dataset.playing = 'false';
}
function play() {
  if (app.ep.step >= Number($('ep-step').max)) setStep(0);
  $('ep-play').innerHTML = '&#x275A;&#x275A;';
  $('ep-play').setAttribute('aria-label', 'pause');
  $('ep-player').dataset.playing = 'true';
  app.ep.timer = setInterval(() => {
    if (app.ep.step >= Number($('ep-step').max)) { pause(); return; }
    setStep(app.ep.step + 1);
  }, Number($('ep-speed').value));
}
$('ep-play').addEventListener('click', () => (app.ep.timer ? pause() : play()));
$('ep-speed').addEventListener('change', () => { if (app.ep.timer) { pause(); play(); } });

async function loadServedReport() {
  showError('ep-error', null);
  try {
    const files = app.config.report.files;
    const r = await fetch('/report/trajectories.jsonl');
    if (!r.ok) { const b = await r.json(); throw new ApiError(r.status, b.error.code, b.error.message); }
    const rows = parseJsonl(await r.text(), 'trajectories.jsonl');
    setEpisodeSet(files.includes('episodes.json') ? await api('/report/episodes.json') : null);
    loadRows(rows, 'the served report');
  } catch (err) { showError('ep-error', err); }
}
$('ep-load-report').addEventListener('click', loadServedReport);

$('ep-files').addEventListener('change', async (e) => {
  showError('ep-error', null);
  try {
    let rows = null, set = null;
    for (const f of e.target.files) {
      const text = await f.text();
      if (f.name.endsWith('.jsonl')) rows = parseJsonl(text, f.name);
      else {
        const j = JSON.parse(text);
        if (Array.isArray(j.episodes)) set = j; else throw new Error(`${f.name}: expected an episode set (episodes.json) with "episodes"`);
      }
    }
    if (!rows) throw new Error('choose a trajectories.jsonl (with its episodes.json for the goals)');
    setEpisodeSet(set);
    loadRows(rows, [...e.target.files].map((f) => f.name).join(', '));
  } catch (err) { showError('ep-error', err); }
});

// A live server episode: its history has the agent's actions and re-plan estimates (the client
// owns the environment, so there is no true pose); the goal is its graph state.
async function openLive() {
  showError('ep-error', null);
  const id = $('ep-live-id').value.trim();
  try {
    const info = await api('/episodes/' + encodeURIComponent(id));
    let goal = null;
    try {
      const st = await loadStates();
      const g = info.goal_state;
      goal = { x: st.x[g], y: st.y[g], yaw_deg: st.yaw_deg[g], radius: null };
    } catch (_) { goal = null; }
    const row = normRow({ episode_id: info.id, agent: 'lb (live)', actions: info.history.map((h) => h.action), trajectory: [] }, 0);
    row.replans = info.history.filter((h) => h.replanned).map((h) => ({ step: h.step, reason: h.reason || '', estimate: h.estimate ? [h.estimate.x, h.estimate.y, h.estimate.yaw_deg] : null, truth: null }));
    row.live = true; row.goal = goal; row.success = info.arrived;
    app.ep.episodes = new Map();
    loadRows([row], `live episode ${info.id}`);
  } catch (err) { showError('ep-error', err); }
}
$('ep-live-go').addEventListener('click', openLive);

// ---------------- start-up ----------------
async function init() {
  document.body.dataset.tab = 'map';
  app.main = new MapView($('map-main'), '');
  app.second = new MapView($('map-second'), '');
  app.main.layer('localize', locLayer);
  app.main.layer('plan', planLayer);
  try {
    app.config = await api('/viewer/config');
  } catch (err) { showError('map-error', err); return; }
  const c = app.config;
  document.body.dataset.mode = c.mode;
  if (!c.api) {
    $('tab-localize').hidden = true; $('tab-plan').hidden = true;
    tabs.splice(1, 2);
  }
  $('ep-live-row').hidden = !c.api;
  $('show-db').parentElement.hidden = !c.api;
  if (c.map) {
    try {
      app.mapInfo = await api('/map');
      const m = app.mapInfo;
      for (const v of [app.main, app.second]) v.setImage('/map/image.png', m.bounds);
      kv($('map-info'), [
        ['file', esc(m.source)],
        ['size', `${m.width} × ${m.height} px at ${m.resolution} m/px`],
        ['extent', `x ${f2(m.bounds[0])}…${f2(m.bounds[2])} m, y ${f2(m.bounds[1])}…${f2(m.bounds[3])} m`],
        ['graph', m.states != null ? `${m.states} states, ${m.headings} headings` : 'built on demand'],
      ]);
    } catch (err) { showError('map-error', err); }
  } else {
    kv($('map-info'), [['map', 'none loaded (the episodes are drawn on blank axes)']]);
    $('show-states').parentElement.hidden = true;
  }
  if (c.report) {
    $('ep-report-row').hidden = false;
    if (c.report.files.includes('trajectories.jsonl')) await loadServedReport();
  }
  // A link may name the tab to open: /#episodes, /#plan, ...
  const want = tabs.find((t) => '#' + t.id.replace('tab-', '') === location.hash);
  if (want) selectTab(want);
  document.body.dataset.ready = '1';
  status(c.mode === 'report' ? 'report viewer' : 'connected');
}
init();
